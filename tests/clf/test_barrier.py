"""The obstacle HOCBF: closed-form Lie derivatives against autograd and finite differences,
the QP rows, and forward invariance of the safe set under the CBF-CLF-QP on sampled states."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.clf import CLFQPConfig, clf_qp_problem, lane_keeping_clf
from attclf.clf.barrier import (
    Footprint,
    barrier_terms_one,
    hocbf_constraint,
    hocbf_rows_one,
    inflate,
    inflate_one,
    obstacle_barrier,
    obstacle_barrier_terms,
    psi1,
)
from attclf.clf.builder import cbf_clf_qp_problem
from attclf.control.cbf_clf_qp import CBFCLFQPController, CBFConfig
from attclf.control.clf_qp import CLFQPController
from attclf.dynamics import VehicleParams, control_affine, plant_step
from attclf.qp import solve_qp

P = VehicleParams()
# Road-aligned (constant half-extents) and heading-aware (a_d(mu)) footprints,
# and the shapes: p = 8 (default), an ellipse stretched along the road
CARS = [Footprint().shape, Footprint(heading_eps=0.05).shape, Footprint(heading_eps=0.2, power=2, stretch=2.0).shape]
CAR_IDS = ["road-aligned", "heading-aware", "heading-aware-ellipse"]


def _states(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack((u(0, 40), u(-1.5, 1.5), u(-0.3, 0.3), u(2, 14), u(-0.5, 0.5)), dim=-1)
    kappa = u(-0.03, 0.03)
    obstacles = torch.stack((u(10, 30), u(-1.5, 1.5), u(1, 4), u(0.5, 2)), dim=-1).reshape(n, 1, 4)
    return x, kappa, obstacles.expand(n, 2, 4) + torch.tensor([[0.0, 0, 0, 0], [7.0, 0.5, 0, 0]], dtype=torch.float64)


@pytest.mark.parametrize("car", CARS, ids=CAR_IDS)
def test_lie_derivatives_match_autograd(car):
    """L_g b = 0 (relative degree 2, the heading-aware a(mu) included: mu has no control in
    mu'), and the closed-form L_f b, L_f^2 b, L_g L_f b equal autograd's."""
    x, kappa, obstacles = _states(64)
    terms = obstacle_barrier_terms(x, kappa, obstacles, P, shape=car)
    x_ = x.clone().requires_grad_(True)
    f, g = control_affine(x_, kappa, P)
    b = obstacle_barrier(x_, obstacles, car)
    for k in range(obstacles.shape[1]):
        (db,) = torch.autograd.grad(b[:, k].sum(), x_, create_graph=True)
        assert torch.allclose((db.unsqueeze(-1) * g).sum(-2), torch.zeros(64, 2, dtype=torch.float64))  # L_g b = 0
        Lfb = (db * f).sum(-1)
        (dLfb,) = torch.autograd.grad(Lfb.sum(), x_, create_graph=True)
        torch.testing.assert_close(terms.b[:, k], b[:, k].detach(), rtol=0, atol=1e-12)
        torch.testing.assert_close(terms.Lfb[:, k], Lfb.detach(), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(terms.Lf2b[:, k], (dLfb * f).sum(-1).detach(), rtol=1e-10, atol=1e-9)
        torch.testing.assert_close(terms.LgLfb[:, k], (dLfb.unsqueeze(-1) * g).sum(-2).detach(), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("car", CARS, ids=CAR_IDS)
def test_second_derivative_matches_finite_differences_along_the_plant(car):
    """b'' = L_f^2 b + L_g L_f b u against a central difference of b over a short RK4 step."""
    x, kappa, obstacles = _states(32, seed=1)
    u = torch.stack((torch.linspace(-3, 3, 32), torch.linspace(0.5, -0.5, 32)), dim=-1).double()
    h = 2e-4
    mid = plant_step(x, u, h, lambda s: kappa, P)
    end = plant_step(mid, u, h, lambda s: kappa, P)
    terms = obstacle_barrier_terms(mid, kappa, obstacles, P, shape=car)
    fd = (obstacle_barrier(end, obstacles, car) - 2 * obstacle_barrier(mid, obstacles, car)
          + obstacle_barrier(x, obstacles, car)) / h**2
    b_dd = terms.Lf2b + (terms.LgLfb * u.unsqueeze(1)).sum(-1)
    torch.testing.assert_close(fd, b_dd, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("car", CARS, ids=CAR_IDS)
def test_float_terms_and_rows_of_one_frame_equal_the_tensor_ones(car):
    """barrier_terms_one, hocbf_rows_one and inflate_one (the control step's floats) against the
    batched torch terms: the same closed form, equal to the round-off of the two libms."""
    x, kappa, obstacles = _states(64, seed=5)
    obstacles = obstacles.clone()
    obstacles[:8, 0, :2] = x[:8, None, :2].squeeze(1)  # the car at an obstacle's centre: the floored norm
    terms = obstacle_barrier_terms(x, kappa, obstacles, P, shape=car)
    G, h = hocbf_constraint(terms, 0.7, 1.9)
    for i in range(64):
        ours = barrier_terms_one(x[i].tolist(), float(kappa[i]), obstacles[i].tolist(), P, car)
        assert len(ours) == 2
        for k, (b, Lfb, Lf2b, g_a, g_w) in enumerate(ours):
            ref = (terms.b[i, k], terms.Lfb[i, k], terms.Lf2b[i, k], *terms.LgLfb[i, k])
            np.testing.assert_allclose((b, Lfb, Lf2b, g_a, g_w), [float(r) for r in ref], rtol=1e-12, atol=1e-12)
        rows = hocbf_rows_one(ours, 0.7, 1.9)
        np.testing.assert_allclose([r[:2] for r in rows], G[i].numpy(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([r[2] for r in rows], h[i].numpy(), rtol=1e-12, atol=1e-12)
    assert barrier_terms_one(x[0].tolist(), 0.0, [], P) == []
    truths = np.array([[12.0, -1.4, 2.2, 0.9], [30.5, 0.8, 0.3, 0.3]])
    for footprint in (Footprint(2.0, 1.0, 0.4), Footprint(2.0, 1.0, 0.4, heading_eps=0.1)):
        np.testing.assert_array_equal(inflate_one(truths.tolist(), footprint), inflate(truths, footprint))


@pytest.mark.parametrize("car", CARS, ids=CAR_IDS)
def test_terms_are_differentiable_in_gains_and_obstacles(car):
    x, kappa, obstacles = _states(8, seed=2)
    obstacles = obstacles.clone().requires_grad_(True)
    p1 = torch.full((8, 2), 1.0, dtype=torch.float64, requires_grad=True)
    G, h = hocbf_constraint(obstacle_barrier_terms(x, kappa, obstacles, P, shape=car), p1, 2.0)
    (h.sum() + G.sum()).backward()
    assert obstacles.grad is not None and torch.isfinite(obstacles.grad).all() and obstacles.grad.abs().sum() > 0
    assert p1.grad is not None and p1.grad.abs().sum() > 0


@pytest.mark.parametrize("shape", [{}, {"power": 2, "stretch": 2.0}], ids=["p8", "ellipse"])
def test_heading_aware_barrier_keeps_the_turned_car_clear_where_the_road_aligned_one_does_not(shape):
    """b >= 0 of the heading-aware barrier keeps the turned car's bounding box (the box the
    simulator's collision test uses) at least the margin clear of the obstacle, on states all
    around it with |mu| up to 0.6 rad; the road-aligned barrier with the same margin lets
    turned cars touch it."""
    from attclf.sim.obstacles import Obstacles, clearance

    g = torch.Generator().manual_seed(7)
    n = 4000
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack((r(-14, 14), r(-5, 5), r(-0.6, 0.6), r(2, 10), r(-0.3, 0.3)), dim=-1)
    truths = np.array([[0.0, 0.0, 2.2, 0.9]])
    obstacles = Obstacles(truths, ("car",), np.ones(1), np.ones((1, 3)))
    gap = torch.tensor([float(clearance(xi, obstacles)[0]) for xi in x.numpy()], dtype=torch.float64)
    for footprint, keeps in ((Footprint(margin=0.3, heading_eps=0.05, **shape), True),
                             (Footprint(margin=0.3, **shape), False)):
        inflated = inflate(torch.from_numpy(truths), footprint)
        safe = obstacle_barrier(x, inflated, footprint.shape)[:, 0] >= 0
        assert safe.sum() > n // 3
        if keeps:
            assert float(gap[safe].min()) >= footprint.margin - 1e-9
        else:
            assert int((gap[safe] == 0).sum()) >= 10
    # at mu = 0 the heading-aware box is the road-aligned one widened by the smoothing alone:
    # its side passes half_length * eps (scaled) further out, its ends by what turning can add
    turned = Footprint(margin=0.3, heading_eps=0.05, **shape)
    aligned = inflate(torch.from_numpy(truths), Footprint(margin=0.3, **shape))[0]
    car = turned.shape
    longer = (float(np.hypot(turned.half_length, turned.half_width)) - turned.half_length) * turned.scales[0]
    assert car.eps == 0.05
    side = torch.tensor([[0.0, float(aligned[3]) + car.half_length * car.eps, 0.0, 8.0, 0.0],
                         [float(aligned[2]) + longer, 0.0, 0.0, 8.0, 0.0]], dtype=torch.float64)
    b = obstacle_barrier(side, inflate(torch.from_numpy(truths), turned), car)
    torch.testing.assert_close(b, torch.zeros(2, 1, dtype=torch.float64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_gains_must_be_positive(bad):
    x, kappa, obstacles = _states(2)
    with pytest.raises(ValueError, match="p1, p2"):
        hocbf_constraint(obstacle_barrier_terms(x, kappa, obstacles, P), bad, 1.0)


def test_bad_obstacles_are_refused():
    x, kappa, obstacles = _states(2)
    with pytest.raises(ValueError, match="half-extents"):
        obstacle_barrier_terms(x, kappa, obstacles * torch.tensor([1.0, 1, -1, 1], dtype=torch.float64), P)
    with pytest.raises(ValueError, match=r"\(\.\.\., K, 4\)"):
        obstacle_barrier_terms(x, kappa, obstacles[..., :3], P)


def test_barrier_rows_are_hard_and_the_relaxed_problem_has_its_own_slack():
    x, kappa, obstacles = _states(4)
    c = CLFQPConfig()
    qp = clf_qp_problem(lane_keeping_clf(x, kappa, c.k1, c.k2, c.c1, P), torch.zeros(4, 2, dtype=torch.float64), c.eps, P)
    G_cbf, h_cbf = hocbf_constraint(obstacle_barrier_terms(x, kappa, obstacles, P), 1.0, 2.0)
    _, _, G, h = cbf_clf_qp_problem(qp, G_cbf, h_cbf)
    assert G.shape == (4, 7, 3) and h.shape == (4, 7) and torch.all(G[:, 5:, 2] == 0)
    Q4, p4, G4, h4 = cbf_clf_qp_problem(qp, G_cbf, h_cbf, cbf_slack=True)
    assert Q4.shape == (4, 4, 4) and G4.shape == (4, 8, 4) and torch.all(G4[:, 5:7, 3] == -1)
    z = solve_qp(Q4, p4, G4, h4)
    sigma = z[:, 3]
    assert torch.all(sigma >= -1e-9)
    assert torch.all(torch.einsum("bkn,bn->bk", G[:, 5:], z[:, :3]) <= h[:, 5:] + sigma.unsqueeze(-1) + 1e-9)


def test_without_obstacles_the_controller_is_the_clf_qp():
    x, kappa, _ = _states(16, seed=3)
    ctrl = CBFCLFQPController()
    u, infeasible = ctrl.control(x, kappa, torch.zeros(16, 0, 4, dtype=torch.float64))
    torch.testing.assert_close(u, CLFQPController().control(x, kappa), rtol=0, atol=1e-9)
    assert not infeasible.any()


def _roll(ctrl: CBFCLFQPController, x: torch.Tensor, kappa: float, obstacles: torch.Tensor, steps: int, dt: float):
    """Closed loop on a constant-curvature road; returns the barrier values (steps+1, B, K) of
    the inflated obstacles and the per-step infeasible flags (steps, B)."""
    k = torch.full((x.shape[0],), kappa, dtype=torch.float64)
    inflated, shape = inflate(obstacles, ctrl.cbf.footprint), ctrl.cbf.footprint.shape
    bs, flags = [obstacle_barrier(x, inflated, shape)], []
    for _ in range(steps):
        u, infeasible = ctrl.control(x, k, obstacles)
        x = plant_step(x, u, dt, lambda s: k, P)
        bs.append(obstacle_barrier(x, inflated, shape))
        flags.append(infeasible)
    return torch.stack(bs), torch.stack(flags)


@pytest.mark.parametrize("kappa", [0.0, 0.02])
@pytest.mark.parametrize("cbf", [CBFConfig(p1=1.0, p2=2.0, footprint=Footprint()), CBFConfig()],
                         ids=["road-aligned-box", "default"])
def test_forward_invariance_on_sampled_states(kappa, cbf):
    """Cars started inside the safe set {b >= 0, psi_1 >= 0} behind an obstacle that blocks part
    of the lane stay outside it while the QP stays feasible (up to the step's error), and they
    do come up to the boundary; the CLF-QP alone drives a quarter of them into the obstacle.
    For the road-aligned box and the default heading-aware ellipse (its own gains)."""
    g = torch.Generator().manual_seed(4)
    n = 32
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack((torch.zeros(n, dtype=torch.float64), r(-0.5, 0.5), r(-0.05, 0.05), r(5, 10),
                     torch.zeros(n, dtype=torch.float64)), dim=-1)
    obstacles = torch.stack((r(25, 35), r(-1.2, 1.2), torch.full((n,), 2.2, dtype=torch.float64),
                             torch.full((n,), 0.9, dtype=torch.float64)), dim=-1).unsqueeze(1)
    ctrl = CBFCLFQPController(cbf=cbf)
    start = obstacle_barrier_terms(x, torch.full((n,), kappa, dtype=torch.float64), inflate(obstacles, cbf.footprint), P,
                                   shape=cbf.footprint.shape)
    assert (start.b > 0).all() and (psi1(start, ctrl.cbf.p1) >= 0).all()
    bs, flags = _roll(ctrl, x, kappa, obstacles, steps=500, dt=0.01)
    feasible = ~flags.any(0)
    assert feasible.sum() >= n * 3 // 4
    closest = bs[:, feasible].min(0).values
    assert float(closest.min()) >= -1e-3
    assert float(closest.median()) < 0.15  # within 15 % of the grown half-extents: the barrier kept them out
    k = torch.full((n,), kappa, dtype=torch.float64)
    clf, free = CLFQPController(), x
    hit = torch.zeros(n, dtype=torch.bool)
    for _ in range(500):
        free = plant_step(free, clf.control(free, k), 0.01, lambda s: k, P)
        hit |= obstacle_barrier(free, inflate(obstacles, cbf.footprint), cbf.footprint.shape)[:, 0] < 0
    assert hit.sum() >= n // 4


def test_an_unavoidable_obstacle_is_counted_not_hidden():
    """At 14 m/s, 6 m behind a wide obstacle on the lane centre, no admissible control keeps the
    barrier: the frame is flagged, counted by act(), and u is the least-violating control."""
    from attclf.control.base import Observation

    ctrl = CBFCLFQPController()
    x = torch.tensor([0.0, 0.0, 0.0, 14.0, 0.0], dtype=torch.float64)
    obstacle = torch.tensor([[9.0, 0.2, 2.2, 1.5]], dtype=torch.float64)
    u = ctrl.act(Observation(state=x.numpy(), kappa=0.0, obstacles=obstacle.numpy()))
    assert ctrl.last_infeasible and ctrl.infeasible_frames == 1
    assert u[0] == pytest.approx(-P.u_a_max, abs=1e-6)  # it brakes as hard as it can
    ctrl.reset()
    assert ctrl.infeasible_frames == 0 and not ctrl.last_infeasible
