"""Tests for attclf.qp.solve_qp: exactness against Clarabel and known solutions, gradients, errors."""

from __future__ import annotations

import functools
import itertools

import clarabel
import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from attclf import qp
from attclf.qp import (
    InfeasibleQPError,
    QPError,
    QPInputError,
    QPSolverError,
    QPTolerances,
    solve_qp,
    solve_qp_full,
)

F64 = torch.float64
Z_TOL = 1e-6  # vs Clarabel (an interior-point solver at 1e-10 tolerances)
KKT_TOL = 1e-9  # our own solution, O(1) data
SIZES = [(n, m) for n in range(1, 5) for m in range(1, 11)]


# --------------------------------------------------------------------------- problems


def random_problems(gen: torch.Generator, B: int, n: int, m: int):
    """Random PD Q, and rows with a known strictly feasible point."""
    A = torch.randn(B, n, n, generator=gen, dtype=F64)
    Q = A @ A.mT + 0.1 * torch.eye(n, dtype=F64)
    p = 2 * torch.randn(B, n, generator=gen, dtype=F64)
    G = torch.randn(B, m, n, generator=gen, dtype=F64)
    z0 = torch.randn(B, n, generator=gen, dtype=F64)
    h = (G @ z0[..., None])[..., 0] + torch.rand(B, m, generator=gen, dtype=F64)
    return Q, p, G, h


def problem_from_kkt(gen: torch.Generator, n: int, G: torch.Tensor, lam: torch.Tensor,
                     active: torch.Tensor, margin: float = 0.5):
    """(Q, p, h, z*) such that z* is the optimum with multipliers lam (lam > 0 only on active)."""
    A = torch.randn(n, n, generator=gen, dtype=F64)
    Q = A @ A.T + 0.5 * torch.eye(n, dtype=F64)
    z = torch.randn(n, generator=gen, dtype=F64)
    slack = margin + torch.rand(G.shape[0], generator=gen, dtype=F64)
    h = G @ z + torch.where(active, 0.0, slack)
    p = -Q @ z - G.T @ lam
    return Q, p, h, z


def att_clf_problems(gen: torch.Generator, B: int):
    """The project's CLF-QP (eq. 3): z = (u_a, u_omega, slack), CLF row plus the box."""
    from attclf.clf import clf_qp_problem
    from attclf.clf import CLFTerms

    V = 3 * torch.rand(B, generator=gen, dtype=F64)
    LfV = 10 * torch.randn(B, generator=gen, dtype=F64)
    LgV = 5 * torch.randn(B, 2, generator=gen, dtype=F64)
    u_ref = torch.stack([4 * torch.randn(B, generator=gen, dtype=F64), torch.zeros(B, dtype=F64)], -1)
    return clf_qp_problem(CLFTerms(V, LfV, LgV), u_ref, eps=1.0)


def clarabel_solve(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Reference solution. Clarabel 0.x with its default equilibration stalls (MaxIterations,
    far from the optimum) on a few att-CLF problems; without equilibration it solves them."""
    for equilibrate, tol in ((True, 1e-10), (False, 1e-10), (False, 1e-8)):
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.equilibrate_enable = equilibrate
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
        solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(Q)), p, sp.csc_matrix(G), h,
                                        [clarabel.NonnegativeConeT(len(h))], settings)
        sol = solver.solve()
        if str(sol.status) == "Solved":
            return np.asarray(sol.x)
    raise AssertionError(f"Clarabel failed on the reference problem: {sol.status}")


def assert_kkt(Q, p, G, h, sol, tol=KKT_TOL):
    """KKT residuals of our solution, relative to the size of the terms they balance."""
    z, lam = sol.z, sol.lam
    Gz = (G @ z[..., None])[..., 0]
    Qz, Glam = (Q @ z[..., None])[..., 0], (G.mT @ lam[..., None])[..., 0]
    row_scale = 1 + torch.maximum(Gz.abs(), h.abs()).amax(-1, keepdim=True)
    stat_scale = 1 + torch.stack([Qz.abs(), p.abs(), Glam.abs()]).amax((0, -1))[..., None]
    slack = h - Gz
    assert ((Qz + p + Glam).abs() / stat_scale).max() <= tol  # stationarity
    assert (-slack / row_scale).max() <= tol  # primal feasibility
    assert (-lam / stat_scale).max() <= tol  # dual feasibility
    assert ((lam * slack).abs() / ((1 + lam.abs()) * row_scale)).max() <= tol  # complementarity
    assert (slack * sol.active / row_scale).abs().max() <= tol  # the active set is active
    assert (lam * ~sol.active).abs().max() == 0


def compare_with_clarabel(Q, p, G, h) -> float:
    sol = solve_qp_full(Q, p, G, h)
    assert_kkt(Q, p, G, h, sol)
    ref = np.stack([clarabel_solve(*(x[i].numpy() for x in (Q, p, G, h))) for i in range(len(Q))])
    err = np.abs(sol.z.numpy() - ref).max()
    assert err <= Z_TOL
    return err


# --------------------------------------------------------------------------- exactness


def test_reference_matches_cvxpy_with_clarabel():
    """The direct Clarabel reference agrees with cvxpy's CLARABEL path."""
    gen = torch.Generator().manual_seed(1)
    Q, p, G, h = random_problems(gen, 20, 3, 5)
    for i in range(20):
        z = cp.Variable(3)
        L = np.linalg.cholesky(Q[i].numpy())
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ z) + p[i].numpy() @ z),
                          [G[i].numpy() @ z <= h[i].numpy()])
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        ours = solve_qp(Q[i], p[i], G[i], h[i]).numpy()
        np.testing.assert_allclose(ours, z.value, atol=Z_TOL)
        np.testing.assert_allclose(ours, clarabel_solve(Q[i].numpy(), p[i].numpy(), G[i].numpy(), h[i].numpy()), atol=Z_TOL)


@pytest.mark.parametrize("n, m", SIZES)
def test_random_problems_match_clarabel(n, m):
    gen = torch.Generator().manual_seed(100 * n + m)
    compare_with_clarabel(*random_problems(gen, 40, n, m))


def test_att_clf_problems_match_clarabel():
    gen = torch.Generator().manual_seed(7)
    compare_with_clarabel(*att_clf_problems(gen, 1000))


@pytest.mark.parametrize("n, m", [(2, 4), (3, 5), (3, 8), (4, 10)])
def test_degenerate_known_solutions(n, m):
    """Active rows with zero multipliers, optima exactly on a vertex, duplicate/parallel rows."""
    gen = torch.Generator().manual_seed(10 * n + m)
    for trial in range(60):
        G = torch.randn(m, n, generator=gen, dtype=F64)
        k = int(torch.randint(0, min(m, n) + 1, (1,), generator=gen))
        active = torch.zeros(m, dtype=torch.bool)
        active[torch.randperm(m, generator=gen)[:k]] = True
        lam = torch.where(active, torch.rand(m, generator=gen, dtype=F64) + 0.1, 0.0)
        kind = trial % 4
        if kind == 0 and k:  # some active rows have zero multiplier
            lam[active.nonzero()[0]] = 0.0
        elif kind == 1:  # unconstrained optimum on a vertex: all multipliers zero
            lam.zero_()
        elif kind == 2 and k and m > k:  # duplicate of an active row
            i, j = int(active.nonzero()[0]), int((~active).nonzero()[0])
            G[j] = G[i]
            active[j] = True
            lam[j] = 0.0
        elif kind == 3 and m > k:  # parallel rows: a scaled copy and an opposite (slab) row
            j = int((~active).nonzero()[0])
            i = int(active.nonzero()[0]) if k else (j + 1) % m
            G[j] = (-1.0 if trial % 8 == 3 else 2.5) * G[i]
            if k:
                active[j] = True
                lam[j] = 0.0
        Q, p, h, z_star = problem_from_kkt(gen, n, G, lam, active)
        sol = solve_qp_full(Q, p, G, h)
        assert_kkt(Q[None], p[None], G[None], h[None], type(sol)(sol.z[None], sol.lam[None], sol.active[None]))
        assert (sol.z - z_star).abs().max() <= 1e-9
        if len({tuple(r) for r in G[sol.active].tolist()}) < int(sol.active.sum()):
            pytest.fail("chosen active set has duplicate rows")
        assert not sol.active.any() or torch.linalg.matrix_rank(G[sol.active]) == int(sol.active.sum())
        # Interior-point accuracy degrades under degeneracy (seen: 5e-6), so the exact z* above
        # is the real check and Clarabel only a sanity check here.
        ref = clarabel_solve(Q.numpy(), p.numpy(), G.numpy(), h.numpy())
        assert np.abs(sol.z.numpy() - ref).max() <= 1e-4


def test_zero_row_is_ignored_when_satisfied():
    Q, p = torch.eye(2, dtype=F64), torch.tensor([1.0, -1.0], dtype=F64)
    G = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=F64)
    for h0 in (0.0, 1.0):
        z = solve_qp(Q, p, G, torch.tensor([h0, -2.0], dtype=F64))
        torch.testing.assert_close(z, torch.tensor([-2.0, 1.0], dtype=F64))


# --------------------------------------------------------------------------- gradients


def nondegenerate(gen, n, m):
    G = torch.randn(m, n, generator=gen, dtype=F64)
    k = int(torch.randint(0, min(m, n) + 1, (1,), generator=gen))
    active = torch.zeros(m, dtype=torch.bool)
    active[torch.randperm(m, generator=gen)[:k]] = True
    lam = torch.where(active, torch.rand(m, generator=gen, dtype=F64) + 0.5, 0.0)
    Q, p, h, _ = problem_from_kkt(gen, n, G, lam, active)
    return Q, p, G, h


@pytest.mark.parametrize("n, m", [(1, 2), (2, 3), (3, 5), (4, 6)])
def test_gradcheck_all_inputs(n, m):
    gen = torch.Generator().manual_seed(n * m)
    probs = [nondegenerate(gen, n, m) for _ in range(4)]
    args = [torch.stack(x).requires_grad_() for x in zip(*probs)]

    def f(Q, p, G, h):
        sol = solve_qp_full(Q, p, G, h)
        return sol.z, sol.lam

    assert torch.autograd.gradcheck(f, args, atol=1e-6, rtol=1e-5)


def test_gradients_finite_under_degeneracy():
    G = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=F64, requires_grad=True)
    Q = torch.eye(2, dtype=F64, requires_grad=True)
    p = torch.tensor([-1.0, -1.0], dtype=F64, requires_grad=True)
    h = torch.tensor([1.0, 1.0, 1.0, 2.0], dtype=F64, requires_grad=True)  # vertex at (1,1)
    solve_qp(Q, p, G, h).sum().backward()
    for x in (Q, p, G, h):
        assert torch.isfinite(x.grad).all()


def test_gradient_matches_equality_constrained_qp():
    """Through the att-CLF matrices, d z / d inputs equals the closed-form KKT derivative."""
    gen = torch.Generator().manual_seed(3)
    Q, p, G, h = (x.requires_grad_() for x in att_clf_problems(gen, 64))
    sol = solve_qp_full(Q, p, G, h)
    w = torch.randn(64, 3, generator=gen, dtype=F64)
    (sol.z * w).sum().backward()
    for i in range(64):
        S = sol.active[i]
        Gs = G[i, S].detach()
        K = torch.zeros(3 + len(Gs), 3 + len(Gs), dtype=F64)
        K[:3, :3], K[:3, 3:], K[3:, :3] = Q[i].detach(), Gs.T, Gs
        v = torch.linalg.solve(K, torch.cat([w[i], torch.zeros(len(Gs), dtype=F64)]))
        torch.testing.assert_close(p.grad[i], -v[:3])
        torch.testing.assert_close(h.grad[i, S], v[3:])


# --------------------------------------------------------------------------- dtypes, shapes


def test_float32_matches_float64():
    gen = torch.Generator().manual_seed(5)
    args = att_clf_problems(gen, 200)
    z64 = solve_qp(*args)
    args32 = [x.float().requires_grad_() for x in args]
    z32 = solve_qp(*args32)
    assert z32.dtype == torch.float32
    z_of_f32_data = solve_qp(*(x.detach().double() for x in args32))
    torch.testing.assert_close(z32, z_of_f32_data.float(), rtol=0, atol=2e-6 * (1 + z64.abs().max().item()))
    z32.sum().backward()
    assert all(x.grad.dtype == torch.float32 and torch.isfinite(x.grad).all() for x in args32)


def test_broadcasting():
    gen = torch.Generator().manual_seed(6)
    Q, p, G, h = random_problems(gen, 5, 3, 4)
    z = solve_qp(Q[0], p, G[0], h)
    assert z.shape == (5, 3)
    for i in range(5):
        torch.testing.assert_close(z[i], solve_qp(Q[0], p[i], G[0], h[i]))
    assert solve_qp(Q[0], p[0], G[0], h[0]).shape == (3,)
    assert solve_qp(Q[:1], p, G, h).shape == (5, 3)
    sol = solve_qp_full(Q[0], p[0], G[0], h[0])
    assert sol.lam.shape == (4,) and sol.active.shape == (4,) and sol.active.dtype == torch.bool


# --------------------------------------------------------------------------- errors


def test_infeasible_names_indices():
    gen = torch.Generator().manual_seed(9)
    Q, p, G, h = random_problems(gen, 8, 2, 3)
    G[2, 0], h[2, 0], G[2, 1], h[2, 1] = G[2, 1], -h[2, 1] - 1, -G[2, 1], h[2, 1]  # g z <= -b-1, -g z <= b
    G[5] = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], dtype=F64)
    h[5] = torch.tensor([1.0, -2.0, 0.0], dtype=F64)  # z0 <= 1 and z0 >= 2
    with pytest.raises(InfeasibleQPError, match=r"indices \[2, 5\]") as info:
        solve_qp(Q, p, G, h)
    assert info.value.indices == (2, 5)
    assert isinstance(info.value, QPError) and isinstance(info.value, ValueError)


def test_infeasible_zero_row():
    with pytest.raises(InfeasibleQPError):
        solve_qp(torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), torch.zeros(1, 2, dtype=F64),
                 torch.tensor([-1.0], dtype=F64))


@pytest.mark.parametrize("name", ["Q", "p", "G", "h"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_inputs(name, value):
    gen = torch.Generator().manual_seed(10)
    args = dict(zip("QpGh", random_problems(gen, 4, 3, 5)))
    args[name][3].view(-1)[0] = value
    with pytest.raises(QPInputError, match=rf"non-finite values in {name} at batch indices \[3\]") as info:
        solve_qp(**args)
    assert info.value.indices == (3,)


def test_not_positive_definite():
    gen = torch.Generator().manual_seed(11)
    Q, p, G, h = random_problems(gen, 4, 3, 5)
    Q[1] = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=F64))
    Q[3] = torch.zeros(3, 3, dtype=F64)
    with pytest.raises(QPInputError, match=r"not positive definite .* indices \[1, 3\]"):
        solve_qp(Q, p, G, h)


@pytest.mark.parametrize(
    "shapes, match",
    [
        (((3, 3), (4,), (5, 3), (5,)), r"p: expected shape \(3,\) or \(B, 3\)"),
        (((3, 2), (3,), (5, 3), (5,)), r"Q: expected shape \(n, n\)"),
        (((3, 3), (3,), (5, 2), (5,)), r"G: expected shape \(m, 3\) or \(B, m, 3\)"),
        (((3, 3), (3,), (5, 3), (4,)), r"h: expected shape \(5,\) or \(B, 5\)"),
        (((2, 3, 3), (3, 3), (5, 3), (5,)), "batch sizes do not broadcast"),
        (((3, 3), (3,), (0, 3), (1,)), "m >= 1"),
    ],
)
def test_bad_shapes(shapes, match):
    args = [torch.ones(s, dtype=F64) for s in shapes]
    with pytest.raises(QPInputError, match=match):
        solve_qp(*args)


def test_bad_dtypes_and_types():
    Q, p, G, h = torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), torch.ones(1, 2, dtype=F64), torch.ones(1, dtype=F64)
    with pytest.raises(QPInputError, match="share dtype"):
        solve_qp(Q.float(), p, G, h)
    with pytest.raises(QPInputError, match="float32 or float64"):
        solve_qp(Q, p, G, h.long())
    with pytest.raises(QPInputError, match="h must be a torch.Tensor"):
        solve_qp(Q, p, G, [1.0])


@pytest.mark.parametrize("path", ["kernel", "tensor"])
def test_too_many_candidates_for_the_enumeration(path):
    args = torch.eye(20, dtype=F64), torch.zeros(20, dtype=F64), torch.ones(30, 20, dtype=F64), torch.ones(30, dtype=F64)
    with pytest.raises(QPInputError, match="candidate active sets .* use path='ipm' or 'auto'"):
        solve_qp(*args, path=path)
    with pytest.raises(QPInputError, match="candidate active sets"):
        qp.tensor_solve(*args)


@pytest.mark.parametrize("path", ["kernel", "tensor"])
def test_numerical_failure_is_reported(path):
    # A pivot tolerance above every pivot discards every non-empty active set, and this
    # feasible problem needs one (z = (1, 0) with row 0 active).
    tol = QPTolerances(pivot=10.0)
    with pytest.raises(QPSolverError, match=r"indices \[0\]"):
        solve_qp(torch.eye(2, dtype=F64), torch.tensor([-2.0, 0.0], dtype=F64), torch.tensor([[1.0, 0.0]], dtype=F64),
                 torch.ones(1, dtype=F64), path=path, tolerances=tol)


def test_tolerances_and_path_are_validated():
    with pytest.raises(ValueError, match=r"QPTolerances.tie must be a finite number >= 0, got -1"):
        QPTolerances(tie=-1.0)
    with pytest.raises(QPInputError, match="path must be one of 'auto', 'kernel', 'tensor', 'ipm', got 'gpu'"):
        solve_qp(torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), torch.ones(1, 2, dtype=F64),
                 torch.ones(1, dtype=F64), path="gpu")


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
