"""Tests for the absolute check of QP solutions (attclf.qp._checks) and the batched
infeasibility diagnosis (attclf.qp._diagnose)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.qp import (
    InfeasibleQPError,
    QPSolverError,
    QPTolerances,
    _kernel,
    solve_qp,
    solve_qp_full,
    tensor_solve,
)
from attclf.qp._checks import kkt_residual
from attclf.qp._diagnose import _linprog_margin, infeasibility_margins

F64 = torch.float64
# |z1| <= 1, |z2| <= 1, z1 + z2 - z3 <= 1
BOX_G = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [1, 1, -1]], dtype=F64)
BOX_H = torch.ones(5, dtype=F64)
BOX_P = torch.tensor([1.0, -1.0, 0.5], dtype=F64)


def random_problems(seed: int, B: int, n: int = 3, m: int = 5):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=F64)
    Q = A @ A.mT + 0.1 * torch.eye(n, dtype=F64)
    p = torch.randn(B, n, generator=g, dtype=F64)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    h = (G @ torch.randn(B, n, 1, generator=g, dtype=F64))[..., 0] + torch.rand(B, m, generator=g, dtype=F64)
    return Q, p, G, h


@pytest.mark.parametrize("scale", [1e-16, 1e-12])
@pytest.mark.parametrize("path", ["auto", "kernel", "tensor", "ipm"])
def test_badly_scaled_q_is_solved_right(scale, path):
    """The dual enumeration loses h next to Q^{-1} p here; its result fails the absolute check
    and the problem is solved again on the data themselves."""
    Q = scale * torch.eye(3, dtype=F64)
    sol = solve_qp_full(Q, BOX_P, BOX_G, BOX_H, path=path)
    torch.testing.assert_close(sol.z, torch.tensor([-1.0, 1.0, -1.0], dtype=F64), rtol=0, atol=1e-9)
    assert (BOX_G @ sol.z - BOX_H).max() <= 1e-12
    assert float(sol.residual) <= 1e-8


def test_tensor_solve_reports_the_badly_scaled_problem_as_not_solved():
    Q = torch.stack([1e-16 * torch.eye(3, dtype=F64), torch.eye(3, dtype=F64)])
    z, ok = tensor_solve(Q, BOX_P, BOX_G, BOX_H)
    assert ok.tolist() == [False, True]
    assert z[0].isnan().all() and z[1].isfinite().all()


@pytest.mark.parametrize("path", ["kernel", "tensor"])
def test_a_solution_failing_the_check_raises_with_index_and_residual(path):
    Q, p, G, h = random_problems(6, 3)
    res = solve_qp_full(Q, p, G, h, path=path).residual
    assert (res > 0).all() and (res <= 1e-12).all()
    tol = QPTolerances(residual=0.0)  # round-off fails it, and the interior-point retry mostly too
    report = solve_qp_full(Q, p, G, h, tolerances=tol, on_failure="report", path=path)
    failing = tuple(torch.nonzero(~report.ok).flatten().tolist())
    assert len(failing) >= 2 and report.z[~report.ok].isnan().all() and (report.residual[~report.ok] > 0).all()
    with pytest.raises(QPSolverError, match=rf"^QP not solved to tolerance at batch indices \[{', '.join(map(str, failing))}\]: "
                                            r"relative KKT residual .* \[\d.*\] above 0[^\n]*$") as err:
        solve_qp(Q, p, G, h, tolerances=tol, path=path)
    assert err.value.indices == failing


def test_report_mode_flags_each_problem():
    Q, p, G, h = random_problems(0, 4)
    G[2, 1], h[2, 1] = -G[2, 0], -h[2, 0] - 1.0  # g z <= h0 and g z >= h0 + 1
    sol = solve_qp_full(Q, p, G, h, on_failure="report")
    assert sol.ok.tolist() == [True, True, False, True]
    assert sol.z[2].isnan().all() and sol.z[[0, 1, 3]].isfinite().all()
    torch.testing.assert_close(sol.z[[0, 1, 3]], solve_qp(Q[[0, 1, 3]], p[[0, 1, 3]], G[[0, 1, 3]], h[[0, 1, 3]]))


def test_kernel_and_torch_residuals_agree():
    Q, p, G, h = random_problems(1, 50)
    sol = solve_qp_full(Q, p, G, h)
    # perturb the solutions so that every term of the residual is exercised
    g = torch.Generator().manual_seed(2)
    z = sol.z + 1e-6 * torch.randn(sol.z.shape, generator=g, dtype=F64)
    lam = sol.lam + 1e-6 * torch.randn(sol.lam.shape, generator=g, dtype=F64)
    ours = kkt_residual(Q, p, G, h, z, lam)
    kernel = [_kernel._residual(*(x[i].numpy() for x in (Q, p, G, h, z, lam))) for i in range(50)]
    np.testing.assert_allclose(ours.numpy(), kernel, rtol=1e-9, atol=1e-300)  # summation order
    assert (ours > 1e-9).all() and (ours < 1e-3).all()
    assert (sol.residual <= 1e-12).all()


def test_residual_terms_each_catch_their_violation():
    Q, p, G, h = (x[0] for x in random_problems(3, 1))
    sol = solve_qp_full(Q, p, G, h)
    args = [x[None] for x in (Q, p, G, h)]
    base = float(kkt_residual(*args, sol.z[None], sol.lam[None]))
    assert base < 1e-12
    worse = {
        "primal": (sol.z + 0.1 * G[sol.lam.argmax()], sol.lam),
        "stationarity": (sol.z + 0.01, sol.lam),
        "dual": (sol.z, sol.lam - 0.1),
        "complementarity": (sol.z, sol.lam + 0.1 * (sol.lam == 0)),
    }
    for name, (z, lam) in worse.items():
        assert float(kkt_residual(*args, z[None], lam[None])) > 1e-4, name


def test_batched_infeasibility_margins_match_linprog():
    _Q, _p, G, h = random_problems(4, 300)
    gap = 0.1 + torch.rand(150, generator=torch.Generator().manual_seed(5), dtype=F64)
    G[::2, 1], h[::2, 1] = -G[::2, 0], -h[::2, 0] - gap  # every other one infeasible, by a clear gap
    margins = infeasibility_margins(G, h, QPTolerances())
    ref = np.array([_linprog_margin(G[i].numpy(), h[i].numpy()) for i in range(300)])
    np.testing.assert_allclose(margins.numpy(), ref, rtol=0, atol=1e-7)
    assert (margins[::2] > 1e-3).all() and (margins[1::2] < 0).all()


def test_many_infeasible_problems_are_diagnosed_at_once():
    Q, p, G, h = random_problems(5, 20_000)
    G[:, 1], h[:, 1] = -G[:, 0], -h[:, 0] - 0.5
    feasible = torch.arange(0, 20_000, 7)
    G[feasible, 1], h[feasible, 1] = -G[feasible, 0], h[feasible, 0].abs() + 1.0 - h[feasible, 0]
    with pytest.raises(InfeasibleQPError) as err:
        solve_qp(Q, p, G, h)
    expected = sorted(set(range(20_000)) - set(feasible.tolist()))
    assert list(err.value.indices) == expected
