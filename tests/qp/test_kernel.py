"""Tests for attclf.qp._kernel: the compiled CPU enumeration agrees with the tensor path
(same active set, z, multipliers and gradients) and keeps its own arrays."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
import torch

from attclf import qp
from attclf.qp import InfeasibleQPError, QPInputError, solve_qp, solve_qp_full

from .test_solve import (
    F64,
    assert_kkt,
    att_clf_problems,
    nondegenerate,
    problem_from_kkt,
    random_problems,
)

# --------------------------------------------------------------------------- kernel vs tensor path
# Both paths must pick the same active set and solution; "auto" is the kernel on the CPU.


def _kernel_calls(monkeypatch) -> list:
    """Record every call of the kernel's forward (to prove the kernel path was taken)."""
    calls, inner = [], qp._kernel.forward

    def counted(*args):
        calls.append(1)
        return inner(*args)

    monkeypatch.setattr(qp._kernel, "forward", counted)
    return calls


def _hard_problems(gen, B, n, m):
    """Random problems, half with duplicate rows (dependent sets), then optima on vertices
    and active rows with zero multipliers."""
    Q, p, G, h = random_problems(gen, B, n, m)
    Gd = torch.cat([G[: B // 2], G[: B // 2, :1].expand(B // 2, m, n)], 0)
    hd = (Gd @ torch.randn(B, n, 1, generator=gen, dtype=F64))[..., 0] + 0.1
    probs = [(Q[i], p[i], G[i], h[i]) for i in range(B)] + [(Q[i], p[i], Gd[i], hd[i]) for i in range(B)]
    for trial in range(B):
        G1 = torch.randn(m, n, generator=gen, dtype=F64)
        active = torch.zeros(m, dtype=torch.bool)
        active[torch.randperm(m, generator=gen)[: min(m, n)]] = True
        lam = torch.where(active, torch.rand(m, generator=gen, dtype=F64), 0.0)
        lam[active.nonzero()[0]] = 0.0
        Q1, p1, h1, _ = problem_from_kkt(gen, n, G1, lam if trial % 2 else torch.zeros(m, dtype=F64), active)
        probs.append((Q1, p1, G1, h1))
    return probs


def _stacked(probs):
    return tuple(torch.stack(x) for x in zip(*probs))


@pytest.mark.parametrize("n, m", [(1, 2), (2, 4), (3, 5), (3, 8), (4, 10)])
def test_kernel_and_tensor_forwards_agree(n, m, monkeypatch):
    gen = torch.Generator().manual_seed(1000 + 10 * n + m)
    probs = _hard_problems(gen, 12, n, m)
    calls = _kernel_calls(monkeypatch)
    one = [solve_qp_full(*args) for args in probs]  # unbatched: batch 1
    batch = solve_qp_full(*_stacked(probs))
    assert len(calls) == len(probs) + 1
    ref = solve_qp_full(*_stacked(probs), path="tensor")
    assert len(calls) == len(probs) + 1
    for sol in (batch, type(batch)(*(torch.stack(x) for x in list(zip(*one))[:3]))):
        assert torch.equal(sol.active, ref.active)
        torch.testing.assert_close(sol.z, ref.z, rtol=0, atol=1e-12)
        torch.testing.assert_close(sol.lam, ref.lam, rtol=1e-10, atol=1e-10)
    assert_kkt(*_stacked(probs), batch)


@pytest.mark.parametrize("n, m", [(1, 2), (2, 4), (3, 5), (4, 10)])
def test_kernel_and_tensor_backwards_agree(n, m, monkeypatch):
    gen = torch.Generator().manual_seed(2000 + 10 * n + m)
    base = _stacked(_hard_problems(gen, 8, n, m))
    B = base[0].shape[0]
    wz, wl = torch.randn(B, n, generator=gen, dtype=F64), torch.randn(B, m, generator=gen, dtype=F64)

    def grads(rows, path="auto"):
        args = [x[rows].clone().requires_grad_(True) for x in base]
        sol = solve_qp_full(*args, path=path)
        ((sol.z * wz[rows]).sum() + (sol.lam * wl[rows]).sum()).backward()
        return [x.grad for x in args]

    calls = _kernel_calls(monkeypatch)
    batched, single = grads(slice(None)), [grads(slice(i, i + 1)) for i in range(3)]
    assert len(calls) == 4
    ref = grads(slice(None), "tensor")
    for a, b in zip(batched, ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    for i, g in enumerate(single):
        for a, b in zip(g, ref):
            torch.testing.assert_close(a, b[i : i + 1], rtol=1e-9, atol=1e-10)


def test_kernel_node_order_is_the_tree_order():
    """The node tables (which the tensor path's tree also takes its active masks and subsets
    from) list every subset of at most kmax rows once, by size then lexicographically, the
    order in which the tree's levels are built; the agreement tests above check that both
    paths then choose the same active sets."""
    for m, kmax in ((1, 1), (2, 2), (5, 3), (6, 4), (10, 4)):
        parent, pivot, internal, subset, active = qp._kernel.node_tables(m, kmax)
        rows = [tuple(int(i) for i in s if i < m) for s in subset]
        everything = [c for k in range(kmax + 1) for c in itertools.combinations(range(m), k)]
        assert rows == everything
        assert [tuple(np.flatnonzero(a)) for a in active] == rows
        for t in range(1, len(rows)):  # a child adds one row after its parent's last
            assert rows[t] == rows[parent[t]] + (pivot[t],)
        has_children = [len(r) < kmax and (not r or r[-1] < m - 1) for r in rows]
        assert np.array_equal(internal >= 0, has_children)
        assert sorted(internal[internal >= 0]) == list(range(sum(has_children)))


def test_kernel_gradcheck_and_float32():
    gen = torch.Generator().manual_seed(11)
    for B in (1, 4):
        args = [torch.stack(x).requires_grad_() for x in zip(*(nondegenerate(gen, 3, 5) for _ in range(B)))]
        assert torch.autograd.gradcheck(lambda *a: tuple(solve_qp_full(*a)[:2]), args, atol=1e-6, rtol=1e-5)
    args32 = [x.detach().float().requires_grad_() for x in args]
    z32 = solve_qp(*args32)
    assert z32.dtype == torch.float32 and z32.shape == (4, 3)
    torch.testing.assert_close(z32, solve_qp(*(x.detach().double() for x in args32)).float())
    z32.sum().backward()
    assert all(x.grad.dtype == torch.float32 and x.grad.shape == x.shape for x in args32)


def test_kernel_output_does_not_alias_what_backward_reads():
    Q, p, G, h = (x.requires_grad_() for x in nondegenerate(torch.Generator().manual_seed(5), 3, 5))
    z = solve_qp(Q, p, G, h)
    # dQ and dG are built from z itself (dQ = -sym(vz z')), so they see a corrupted saved z.
    expected = torch.autograd.grad(z.sum(), (Q, G), retain_graph=True)
    z.detach().mul_(100.0)  # a caller scribbling on the output
    for got, want in zip(torch.autograd.grad(z.sum(), (Q, G)), expected):
        torch.testing.assert_close(got, want)


@pytest.mark.parametrize("path", ["kernel", "tensor"])
def test_path_errors(path):
    """Both paths, with and without gradients, name what is wrong."""
    eye, zero = torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64)
    G = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=F64)
    solve_qp = functools.partial(globals()["solve_qp"], path=path)
    for grad in (False, True):
        Q = eye.clone().requires_grad_(grad)
        with pytest.raises(InfeasibleQPError) as err:
            solve_qp(Q, zero, G, torch.tensor([-1.0, -1.0], dtype=F64))
        assert err.value.indices == (0,)
        with pytest.raises(QPInputError, match="positive definite"):
            solve_qp(-Q, zero, G, torch.ones(2, dtype=F64))
        with pytest.raises(QPInputError, match="non-finite values in h"):
            solve_qp(Q, zero, G, torch.tensor([1.0, float("nan")], dtype=F64))
        Qb = torch.stack([eye, eye, eye]).requires_grad_(grad)
        with pytest.raises(InfeasibleQPError) as err:
            solve_qp(Qb, zero, G, torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, 1.0]], dtype=F64))
        assert err.value.indices == (1,)


def test_solve_qp_arrays_matches_solve_qp():
    """The NumPy entry point."""
    gen = torch.Generator().manual_seed(12)
    for B in (1, 7, 300):
        args = att_clf_problems(gen, B)
        z = qp.solve_qp_arrays(*(x.numpy() for x in args))
        assert isinstance(z, np.ndarray) and z.shape == (B, 3)
        np.testing.assert_allclose(z, solve_qp(*args).numpy(), rtol=0, atol=1e-12)
    G = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    with pytest.raises(InfeasibleQPError):
        qp.solve_qp_arrays(np.eye(2)[None], np.zeros((1, 2)), G, -np.ones((1, 2)))
    with pytest.raises(QPInputError, match="h: expected shape"):
        qp.solve_qp_arrays(np.eye(2)[None], np.zeros((1, 2)), G, np.ones((1, 3)))
    with pytest.raises(QPInputError, match="non-finite"):
        qp.solve_qp_arrays(np.eye(2)[None].repeat(3, 0), np.zeros((3, 2)), G.repeat(3, 0),
                           np.array([[1.0, 1.0], [1.0, np.nan], [1.0, 1.0]]))
