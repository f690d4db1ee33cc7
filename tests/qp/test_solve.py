"""Tests for attclf.qp.solve_qp: exactness against Clarabel and known solutions, gradients, errors."""

from __future__ import annotations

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
    from attclf.clf import CLFTerms, clf_qp_problem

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

    assert solve_qp_full(*args).active.any()  # the gradients through G and h are not all zero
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
