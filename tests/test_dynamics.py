import math

import numpy as np
import pytest
import torch

from attclf.dynamics import (
    DELTA,
    MU,
    CurvilinearSingularityError,
    D,
    V,
    VehicleParams,
    control_affine,
    derivative,
    plant_step,
    rk4_step,
)
from attclf.road import Road

P = VehicleParams()


def random_states(n, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.0, -1.5, -0.3, 2.0, -0.5], dtype=dtype)
    hi = torch.tensor([400.0, 1.5, 0.3, 14.0, 0.5], dtype=dtype)
    return lo + (hi - lo) * torch.rand(n, 5, generator=g, dtype=dtype)


def test_defaults_match_the_paper():
    assert P.wheelbase == pytest.approx(2.78)
    assert P.l_r == P.l_f
    assert (P.u_a_max, P.u_omega_max, P.delta_max, P.v_min, P.v_max) == (7.0, 1.0, 0.75, 0.0, 15.0)


@pytest.mark.parametrize("kwargs", [{"l_r": 0.0}, {"l_f": -1.0}, {"v_min": 5.0, "v_max": 5.0},
                                    {"delta_max": 2.0}, {"u_a_max": float("nan")}])
def test_params_are_validated(kwargs):
    with pytest.raises(ValueError):
        VehicleParams(**kwargs)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_control_affine_reproduces_derivative(dtype):
    x = random_states(64, dtype)
    u = torch.randn(64, 2, dtype=dtype)
    kappa = torch.linspace(-0.1, 0.1, 64, dtype=dtype)
    f, g = control_affine(x, kappa, P)
    assert f.shape == (64, 5) and g.shape == (64, 5, 2) and f.dtype == dtype
    xdot = derivative(x, u, kappa, P)
    torch.testing.assert_close(f + (g @ u.unsqueeze(-1)).squeeze(-1), xdot)


def test_straight_road_closed_form():
    # On a straight road with delta = 0: beta = 0, sdot = v cos(mu), ddot = v sin(mu), mudot = 0.
    x = torch.tensor([[3.0, 0.4, 0.2, 8.0, 0.0]], dtype=torch.float64)
    xdot = derivative(x, torch.tensor([[1.5, -0.3]], dtype=torch.float64), 0.0, P)
    expected = torch.tensor([[8 * math.cos(0.2), 8 * math.sin(0.2), 0.0, 1.5, -0.3]], dtype=torch.float64)
    torch.testing.assert_close(xdot, expected)


def test_steady_cornering_keeps_the_car_on_an_arc():
    # With mu = -beta the car moves along the tangent; sin(beta) = kappa l_r then turns it
    # exactly with the road, so d and mu stay put.
    kappa = 0.05
    beta = math.asin(kappa * P.l_r)
    delta = math.atan(math.tan(beta) * P.wheelbase / P.l_r)
    x = torch.tensor([0.0, 0.0, -beta, 8.0, delta], dtype=torch.float64)
    xdot = derivative(x, torch.zeros(2, dtype=torch.float64), kappa, P)
    assert abs(float(xdot[D])) < 1e-12 and abs(float(xdot[MU])) < 1e-12


def test_batched_and_broadcast_shapes():
    x = random_states(12).reshape(3, 4, 5)
    out = derivative(x, torch.zeros(2, dtype=torch.float64), torch.zeros(3, 4, dtype=torch.float64), P)
    assert out.shape == (3, 4, 5)


def test_differentiable_matches_finite_differences():
    x = random_states(4).requires_grad_(True)
    u = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    kappa = torch.tensor([0.02, -0.05, 0.0, 0.08], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: derivative(a, b, c, P), (x, u, kappa))


def test_singularity_is_a_clear_error():
    x = torch.tensor([0.0, 10.0, 0.0, 8.0, 0.0], dtype=torch.float64)
    with pytest.raises(CurvilinearSingularityError, match="centre of curvature"):
        derivative(x, torch.zeros(2, dtype=torch.float64), 0.1, P)
    with pytest.raises(CurvilinearSingularityError):
        derivative(x.clone().fill_(float("nan")), torch.zeros(2, dtype=torch.float64), 0.1, P)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        derivative(torch.zeros(4), torch.zeros(2), 0.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        derivative(torch.zeros(5), torch.zeros(3), 0.0)


def _integrate(x0, u, h, kappa_fn, T=1.0):
    x = x0
    for _ in range(round(T / h)):
        x = rk4_step(x, u, h, kappa_fn, P)
    return x


X0 = torch.tensor([3.0, 0.3, 0.05, 10.0, 0.1], dtype=torch.float64)
U0 = torch.tensor([0.5, 0.2], dtype=torch.float64)


def test_rk4_is_fourth_order_on_a_smooth_road():
    road = Road.arc(0.05)
    ref = _integrate(X0, U0, 1e-3, road.kappa)
    e1 = (_integrate(X0, U0, 0.1, road.kappa) - ref).abs().max()
    e2 = (_integrate(X0, U0, 0.05, road.kappa) - ref).abs().max()
    assert 12 < e1 / e2 < 20  # 2^4 = 16


def test_rk4_sees_a_curvature_change_inside_the_step():
    road = Road(np.array([0.0, 3.5, 4.0, 500.0]), np.array([0.0, 0.0, 0.08, 0.08]))
    ref = _integrate(X0, U0, 1e-3, road.kappa, T=0.1)
    looked_up = rk4_step(X0, U0, 0.1, road.kappa, P)
    frozen = rk4_step(X0, U0, 0.1, lambda s: torch.zeros_like(s), P)
    assert (looked_up - ref).abs().max() < 0.5 * (frozen - ref).abs().max()


def test_plant_holds_the_steering_stop_and_speed_range():
    x = torch.tensor([0.0, 0.0, 0.0, 0.5, 0.7], dtype=torch.float64)
    nxt = plant_step(x, torch.tensor([-7.0, 1.0], dtype=torch.float64), 0.1, lambda s: torch.zeros_like(s), P)
    assert float(nxt[DELTA]) == P.delta_max and float(nxt[V]) == P.v_min
