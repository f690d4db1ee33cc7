"""Tests for the interior-point path (problems past the enumeration limit), equality rows,
qpth's signature and torch.func."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

from attclf.qp import (
    InfeasibleQPError,
    QPInputError,
    UnboundedQPError,
    solve_qp,
    solve_qp_full,
    tensor_solve,
)
from attclf.qp._problems import FAMILIES

F64 = torch.float64


def problems(seed: int, B: int, n: int, m: int, q: int = 0):
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(B, n, n, generator=g, dtype=F64)
    Q = L @ L.mT + 0.1 * torch.eye(n, dtype=F64)
    p = 2 * torch.randn(B, n, generator=g, dtype=F64)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    z0 = torch.randn(B, n, 1, generator=g, dtype=F64)
    h = (G @ z0)[..., 0] + torch.rand(B, m, generator=g, dtype=F64)
    A = torch.randn(B, q, n, generator=g, dtype=F64)
    b = (A @ z0)[..., 0]
    return Q, p, G, h, A, b


def cvxpy_clarabel(Q, p, G, h, A=None, b=None) -> np.ndarray:
    z = cp.Variable(len(p))
    cons = [G @ z <= h] + ([A @ z == b] if A is not None and len(A) else [])
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(Q)) + p @ z), cons).solve(
        solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return z.value


def test_past_the_enumeration_limit_matches_clarabel():
    Q, p, G, h, _, _ = problems(0, 24, 10, 20)  # 616 666 candidate active sets
    sol = solve_qp_full(Q, p, G, h)  # "auto" picks the interior-point path
    assert (sol.residual <= 1e-10).all()
    ref = np.stack([cvxpy_clarabel(*(x[i].numpy() for x in (Q, p, G, h))) for i in range(24)])
    np.testing.assert_allclose(sol.z.numpy(), ref, rtol=0, atol=1e-6)
    explicit = solve_qp(Q, p, G, h, path="ipm")
    assert torch.equal(explicit, sol.z)


@pytest.mark.parametrize("n, m", [(2, 4), (3, 5), (4, 10)])
def test_ipm_equals_the_enumeration(n, m):
    Q, p, G, h, _, _ = problems(n * m, 40, n, m)
    ipm = solve_qp_full(Q, p, G, h, path="ipm")
    enum = solve_qp_full(Q, p, G, h, path="kernel")
    torch.testing.assert_close(ipm.z, enum.z, rtol=0, atol=1e-9)
    torch.testing.assert_close(ipm.lam, enum.lam, rtol=0, atol=1e-8)


def test_ipm_gradcheck_float64():
    Q, p, G, h, A, b = (x[:1].clone().requires_grad_() for x in problems(1, 1, 3, 7, 1))
    assert solve_qp_full(Q, p, G, h, A, b, path="ipm").active.any()  # a row binds: its gradients enter
    assert torch.autograd.gradcheck(lambda *a: solve_qp(*a, path="ipm"), (Q, p, G, h, A, b), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("path", ["kernel", "tensor", "ipm"])
def test_equality_constraints_match_clarabel_and_have_gradients(path):
    Q, p, G, h, A, b = problems(2, 10, 4, 5, 2)
    sol = solve_qp_full(Q, p, G, h, A, b, path=path)
    ref = np.stack([cvxpy_clarabel(*(x[i].numpy() for x in (Q, p, G, h, A, b))) for i in range(10)])
    np.testing.assert_allclose(sol.z.numpy(), ref, rtol=0, atol=1e-6)
    assert ((A @ sol.z[..., None])[..., 0] - b).abs().max() <= 1e-10
    assert sol.nu.shape == (10, 2)
    # stationarity with the equality multipliers
    stat = (Q @ sol.z[..., None])[..., 0] + p + (G.mT @ sol.lam[..., None])[..., 0] + (A.mT @ sol.nu[..., None])[..., 0]
    assert stat.abs().max() <= 1e-9
    args = [x[:1].clone().requires_grad_() for x in (Q, p, G, h, A, b)]
    assert torch.autograd.gradcheck(lambda *a: solve_qp(*a, path=path), args, atol=1e-6, rtol=1e-5)


def test_qpth_signature_with_empty_inequalities():
    Q, p, _, _, A, b = problems(3, 5, 3, 1, 1)
    empty = torch.empty(0, dtype=F64)
    z = solve_qp(Q, p, empty, empty, A, b)
    # min 0.5 z'Qz + p'z  s.t.  a'z = b, in closed form
    K = torch.cat([torch.cat([Q, A.mT], 2), torch.cat([A, torch.zeros(5, 1, 1, dtype=F64)], 2)], 1)
    ref = torch.linalg.solve(K, torch.cat([-p, b], 1))[:, :3]
    torch.testing.assert_close(z, ref, rtol=0, atol=1e-10)
    unconstrained = solve_qp(Q, p, None, None)
    torch.testing.assert_close(unconstrained, torch.linalg.solve(Q, -p), rtol=0, atol=1e-10)
    with pytest.raises(QPInputError, match=r"b: expected shape \(1,\) or \(B, 1\)"):
        solve_qp(Q, p, None, None, A, b[:, :0])


@pytest.mark.parametrize("path", ["kernel", "tensor", "ipm"])
def test_torch_func_grad(path):
    Q, p, G, h, _, _ = (x[0] for x in problems(4, 1, 3, 5))
    w = torch.arange(1.0, 4.0, dtype=F64)
    grad = torch.func.grad(lambda p: (solve_qp(Q, p, G, h, path=path) * w).sum())(p)
    p_ = p.clone().requires_grad_()
    (solve_qp(Q, p_, G, h, path=path) * w).sum().backward()
    assert grad.abs().max() > 0
    torch.testing.assert_close(grad, p_.grad, rtol=1e-9, atol=1e-12)


def test_torch_func_vmap():
    Q, p, G, h, _, _ = problems(5, 6, 3, 5)
    z, ok = torch.func.vmap(lambda p: tensor_solve(Q[0], p, G[0], h[0]))(p)
    assert ok.all()
    torch.testing.assert_close(z, solve_qp(Q[0], p, G[0], h[0]), rtol=0, atol=1e-12)
    with pytest.raises(RuntimeError, match="cannot be traced by torch.func.vmap; use attclf.qp.tensor_solve"):
        torch.func.vmap(lambda p: solve_qp(Q[0], p, G[0], h[0]))(p)


# --------------------------------------------------------------------------- hard families


@pytest.mark.parametrize("family", sorted(FAMILIES))
@pytest.mark.parametrize("n, m", [(10, 20), (3, 5)])
def test_ipm_solves_every_family(family, n, m):
    """Feasible, well-posed problems of each hard family: no failure, KKT residual <= 1e-8
    (the solution is checked in absolute terms before it is returned)."""
    B = 300 if n == 10 else 500
    args = FAMILIES[family](B, n, m, seed=11)
    sol = solve_qp_full(*args, path="ipm", on_failure="report")
    assert sol.ok.all(), f"{int((~sol.ok).sum())} of {B} not solved"
    assert (sol.residual <= 1e-8).all()
    z = solve_qp(*args)  # "auto" raises nothing either
    torch.testing.assert_close(z, sol.z, rtol=0, atol=1e-7)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_ipm_agrees_with_the_enumeration_on_every_family(family):
    args = FAMILIES[family](200, 3, 5, seed=12)
    ipm = solve_qp_full(*args, path="ipm")
    enum = solve_qp_full(*args, path="kernel")
    torch.testing.assert_close(ipm.z, enum.z, rtol=0, atol=1e-7)


@pytest.mark.parametrize("family", ["clustered", "near-degenerate", "nearly parallel", "redundant equalities"])
def test_ipm_agrees_with_clarabel_on_the_hard_families(family):
    Q, p, G, h, A, b = FAMILIES[family](8, 10, 20, seed=13)
    sol = solve_qp_full(Q, p, G, h, A, b, path="ipm")
    ref = np.stack([cvxpy_clarabel(*(x[i].numpy() for x in (Q, p, G, h, A, b))) for i in range(8)])
    # Clarabel stops at an interior point: near a degenerate vertex its z is ~1e-5 off, and
    # never better in objective than our checked one
    np.testing.assert_allclose(sol.z.numpy(), ref, rtol=0, atol=1e-4)
    objective = lambda z: 0.5 * np.einsum("bi,bij,bj->b", z, Q.numpy(), z) + (p.numpy() * z).sum(1)  # noqa: E731
    assert (objective(sol.z.numpy()) <= objective(ref) + 1e-9).all()


def test_redundant_equalities_keep_their_multipliers_and_gradients():
    Q, p, G, h, A, b = FAMILIES["redundant equalities"](4, 4, 6, seed=14)
    sol = solve_qp_full(Q, p, G, h, A, b, path="ipm")
    stat = (Q @ sol.z[..., None])[..., 0] + p + (G.mT @ sol.lam[..., None])[..., 0] + (A.mT @ sol.nu[..., None])[..., 0]
    assert stat.abs().max() <= 1e-9
    # A and b stay fixed: perturbing one of two dependent rows alone makes them inconsistent
    args = [x[:1].clone().requires_grad_() for x in (Q, p, G, h)]
    assert torch.autograd.gradcheck(lambda *a: solve_qp(*a, A[:1], b[:1], path="ipm"), args, atol=1e-6, rtol=1e-5)


# --------------------------------------------------------------------------- ill-posed problems


def test_unbounded_problem_is_diagnosed_as_unbounded():
    Q, p = torch.zeros(2, 3, 3, dtype=F64), torch.tensor([[1.0, -1, 0.5]], dtype=F64).expand(2, 3)
    G, h = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=F64), torch.ones(3, dtype=F64)
    G = torch.stack([G, torch.cat([G, -G])[:3]])  # problem 1: -z1 >= -1 ... still a free descent
    with pytest.raises(UnboundedQPError, match=r"^QP unbounded at batch indices \[0, 1\]: [^\n]*$"):
        solve_qp(Q, p, G, h, path="ipm")


def test_inconsistent_equalities_without_inequalities():
    Q, p = torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64)
    A = torch.tensor([[1.0, 1, 0], [2, 2, 0]], dtype=F64)
    for path in ("auto", "ipm", "tensor"):
        with pytest.raises(InfeasibleQPError, match=r"^QP infeasible at batch indices \[0\]: the equality rows "
                                                     r"A z = b are inconsistent[^\n]*$") as err:
            solve_qp(Q, p, None, None, A, torch.tensor([1.0, 3], dtype=F64), path=path)
        assert "G z <= h" not in str(err.value)
    # consistent dependent rows are solved
    z = solve_qp(Q, p, None, None, A, torch.tensor([1.0, 2], dtype=F64), path="ipm")
    torch.testing.assert_close(z, torch.tensor([0.5, 0.5, 0], dtype=F64), rtol=0, atol=1e-12)


def test_infeasible_with_equalities_names_both():
    Q, p = torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64)
    G, h = torch.tensor([[1.0, 0]], dtype=F64), torch.tensor([-1.0], dtype=F64)
    A, b = torch.tensor([[1.0, 0]], dtype=F64), torch.tensor([0.0], dtype=F64)
    with pytest.raises(InfeasibleQPError, match=r"no z satisfies G z <= h and A z = b"):
        solve_qp(Q, p, G, h, A, b, path="ipm")


@pytest.mark.parametrize("path", ["auto", "kernel", "tensor", "ipm"])
@pytest.mark.parametrize("q", [0, 2])
def test_empty_batch_on_every_path(path, q):
    Q, p, G, h, A, b = (x[:0] for x in problems(0, 1, 3, 5, q))
    sol = solve_qp_full(Q, p, G, h, A, b, path=path)
    assert (sol.z.shape, sol.lam.shape, sol.active.shape, sol.nu.shape, sol.ok.shape) == \
        ((0, 3), (0, 5), (0, 5), (0, q), (0,))
    if q == 0:
        z, ok = tensor_solve(Q, p, G, h)
        assert z.shape == (0, 3) and ok.shape == (0,)


# --------------------------------------------------------------------------- torch.func


def test_vmap_of_grad_gives_per_sample_gradients():
    Q, p, G, h, _, _ = problems(6, 8, 3, 5)
    w = torch.arange(1.0, 4.0, dtype=F64)

    def loss(Q, p, G, h):
        return (tensor_solve(Q, p, G, h)[0] * w).sum()

    per_sample = torch.func.vmap(torch.func.grad(loss, argnums=(0, 1, 2, 3)))(Q, p, G, h)
    for i in range(8):
        args = [x[i].clone().requires_grad_() for x in (Q, p, G, h)]
        ref = torch.autograd.grad(loss(*args), args)
        for got, want in zip(per_sample, ref):
            torch.testing.assert_close(got[i], want, rtol=1e-9, atol=1e-12)
    assert per_sample[1].abs().amax() > 0


def test_jacrev_matches_finite_differences():
    Q, p, G, h, _, _ = (x[0] for x in problems(7, 1, 3, 5))
    assert solve_qp_full(Q, p, G, h).active.any()  # a binding row shapes the Jacobian
    J = torch.func.jacrev(lambda p, h: tensor_solve(Q, p, G, h)[0], argnums=(0, 1))(p, h)
    eps = 1e-6
    for arg, Jx in ((0, J[0]), (1, J[1])):
        x = (p, h)[arg]
        def z_at(x, arg=arg):
            return (tensor_solve(Q, x, G, h) if arg == 0 else tensor_solve(Q, p, G, x))[0]

        fd = torch.stack([(z_at(x + eps * e) - z_at(x - eps * e)) / (2 * eps) for e in torch.eye(len(x), dtype=F64)], 1)
        torch.testing.assert_close(Jx, fd, rtol=0, atol=1e-7)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_torch_iteration_equals_the_compiled_loop(family, monkeypatch):
    """The batched torch stages (what a GPU runs) and the compiled CPU loop solve alike."""
    from attclf.qp import _ipm_kernel

    args = FAMILIES[family](100, 10, 20, seed=15)
    compiled = solve_qp_full(*args, path="ipm", on_failure="report")
    monkeypatch.setattr(_ipm_kernel, "AVAILABLE", False)
    batched = solve_qp_full(*args, path="ipm", on_failure="report")
    assert compiled.ok.all() and batched.ok.all() and (batched.residual <= 1e-8).all()
    torch.testing.assert_close(batched.z, compiled.z, rtol=0, atol=1e-7)
    if family in ("near-degenerate", "nearly parallel"):
        return  # built at degenerate points: a finite difference changes the active set
    Q, p, G, h, A, b = (x[:1] for x in args)
    ph = [p.clone().requires_grad_(), h.clone().requires_grad_()]
    assert torch.autograd.gradcheck(lambda p, h: solve_qp(Q, p, G, h, A, b, path="ipm"), ph, atol=1e-6, rtol=1e-5)
