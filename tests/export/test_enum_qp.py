import pytest
import torch

from attclf.control.clf_qp import clf_qp_matrices
from attclf.clf import lane_keeping_clf
from attclf.export._enum_qp import EnumQP
from attclf.qp import solve_qp

f64 = torch.float64


def close(z, ref, tol=1e-9):
    """Agreement relative to the size of the solution (the slack can be in the hundreds)."""
    return bool(((z - ref).abs() <= tol * (1 + ref.abs().amax(-1, keepdim=True))).all())


def _random_qps(B: int, seed: int, n: int = 3, m: int = 5):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=f64)
    Q = A @ A.mT + 0.3 * torch.eye(n, dtype=f64)
    p = 3 * torch.randn(B, n, generator=g, dtype=f64)
    G = torch.randn(B, m, n, generator=g, dtype=f64)
    h = torch.rand(B, m, generator=g, dtype=f64) + 0.01  # z = 0 is feasible
    return Q, p, G, h


def test_matches_solve_qp_on_random_problems():
    Q, p, G, h = _random_qps(3000, 0)
    z, ok = EnumQP(3, 5)(Q, p, G, h)
    assert ok.all()
    assert close(z, solve_qp(Q, p, G, h))


def test_matches_solve_qp_on_clf_qps():
    g = torch.Generator().manual_seed(1)
    B = 2000
    x = torch.stack([torch.zeros(B, dtype=f64), torch.randn(B, generator=g, dtype=f64),
                     0.2 * torch.randn(B, generator=g, dtype=f64), 5 + 10 * torch.rand(B, generator=g, dtype=f64),
                     0.2 * torch.randn(B, generator=g, dtype=f64)], -1)
    kappa = 0.02 * torch.randn(B, generator=g, dtype=f64)
    att = 0.1 + 3 * torch.rand(B, 3, generator=g, dtype=f64)
    terms = lane_keeping_clf(x, kappa, *att.unbind(-1))
    u_ref = torch.randn(B, 2, generator=g, dtype=f64) * torch.tensor([5.0, 1.0], dtype=f64)
    Q, p, G, h = clf_qp_matrices(terms, u_ref, 1.0)
    z, ok = EnumQP(3, 5)(Q, p, G, h)
    ref = solve_qp(Q, p, G, h)
    assert ok.all()
    assert close(z, ref)
    assert (z[:, :2].abs() >= 1 - 1e-9).any()  # some problems have an active box row


def test_dependent_rows_are_solved():
    Q, p, G, h = _random_qps(200, 2)
    G = torch.cat([G[:, :3], G[:, :1], 2 * G[:, 1:2]], 1)  # a duplicate and a parallel row
    h = torch.cat([h[:, :3], h[:, :1], 2 * h[:, 1:2]], 1)
    z, ok = EnumQP(3, 5)(Q, p, G, h)
    assert ok.all()
    assert close(z, solve_qp(Q, p, G, h))


def test_failures_are_flagged_not_hidden():
    Q, p, G, h = _random_qps(4, 3)
    G[0, 1], h[0, 1] = G[0, 0] * -1, -h[0, 0] - 1.0  # g'z <= h0 and g'z >= h0 + 1: infeasible
    Q[1] = -Q[1]  # not positive definite
    p[2, 0] = float("nan")
    z, ok = EnumQP(3, 5)(Q, p, G, h)
    assert ok.tolist() == [False, False, False, True]


def test_wrong_size_raises():
    Q, p, G, h = _random_qps(2, 4, m=4)
    with pytest.raises(ValueError, match="built for m=5"):
        EnumQP(3, 5)(Q, p, G, h)
