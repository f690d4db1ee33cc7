"""Tests for attclf.control.clf_qp: the classical CLF-QP controller on the shared layer."""

import math

import numpy as np
import pytest
import torch

from attclf.clf import CLFQPConfig, lane_keeping_terms
from attclf.control.base import Observation
from attclf.control.clf_qp import CLFQPController, speed_reference, speed_reference_one
from attclf.dynamics import MATH_OPS, VehicleParams
from attclf.qp import solve_qp


def random_states(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.0, -1.5, -0.3, 3.0, -0.4], dtype=torch.float64)
    hi = torch.tensor([50.0, 1.5, 0.3, 14.0, 0.4], dtype=torch.float64)
    x = lo + (hi - lo) * torch.rand(n, 5, generator=g, dtype=torch.float64)
    return x, 0.2 * torch.rand(n, generator=g, dtype=torch.float64) - 0.1


def test_act_equals_the_batched_control():
    """act (the layer's float path) against control (its batched forward): the same QP; the
    CLF terms differ only by the round-off of math's and torch's sin, cos, atan."""
    ctrl = CLFQPController()
    x, kappa = random_states(200, seed=1)
    batched = ctrl.control(x, kappa)
    for i in range(200):
        u = ctrl.act(Observation(state=x[i].numpy(), kappa=float(kappa[i])))
        assert u.dtype == np.float64 and u.shape == (2,)
        np.testing.assert_allclose(u, batched[i].numpy(), rtol=1e-12, atol=1e-12)
        assert math.isfinite(ctrl.last_slack) and ctrl.last_slack >= -1e-12
        assert ctrl.last_solve_ms > 0
    with pytest.raises(ValueError, match="singularity"):
        ctrl.act(Observation(state=np.array([0.0, 11.0, 0.0, 8.0, 0.0]), kappa=0.1))
    with pytest.raises(ValueError, match="shape"):
        ctrl.act(Observation(state=np.zeros(4), kappa=0.0))


def test_controller_equals_the_scalar_formulas_of_one_frame():
    """The CLF-QP written out on Python floats for one frame (CLF terms over math.*, the five
    rows by hand) gives the controller's control to round-off."""
    c, P = CLFQPConfig(H_a=4.0, eps=1.5), VehicleParams()
    ctrl = CLFQPController(c, P)
    x, kappa = random_states(30, seed=2)
    u = ctrl.control(x, kappa)
    for i in range(30):
        _, d, mu, v, delta = x[i].tolist()
        V, LfV, Lv, Ld = lane_keeping_terms(d, mu, v, delta, float(kappa[i]), c.k1, c.k2, c.c1, P, MATH_OPS)
        ua_ref = min(max(c.k_v * (c.v_target - v), -P.u_a_max), P.u_a_max)
        Q = torch.tensor([[c.H_a, 0, 0], [0, c.H_omega, 0], [0, 0, c.slack_weight]], dtype=torch.float64)
        p = torch.tensor([-c.H_a * ua_ref, 0.0, 0.0], dtype=torch.float64)
        G = torch.tensor([[Lv, Ld, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=torch.float64)
        h = torch.tensor([-LfV - c.eps * V, P.u_a_max, P.u_a_max, P.u_omega_max, P.u_omega_max], dtype=torch.float64)
        torch.testing.assert_close(u[i], solve_qp(Q, p, G, h)[:2], rtol=1e-9, atol=1e-9)


def test_speed_reference_holds_the_target_within_the_actuator_bound():
    P = VehicleParams(u_a_max=3.0)
    v = torch.tensor([0.0, 7.5, 8.0, 20.0, 7.9], dtype=torch.float64)
    u = speed_reference(v, 8.0, 2.0, P)
    torch.testing.assert_close(u[:4], torch.tensor([[3.0, 0.0], [1.0, 0.0], [0.0, 0.0], [-3.0, 0.0]], dtype=torch.float64))
    assert [speed_reference_one(float(s), 8.0, 2.0, P) for s in v] == [tuple(r) for r in u.tolist()]


def test_float32_controller_returns_float64_actions_close_to_float64():
    x, kappa = random_states(10, seed=3)
    u64 = CLFQPController().control(x, kappa)
    ctrl32 = CLFQPController(dtype=torch.float32)
    u32 = np.stack([ctrl32.act(Observation(state=x[i].numpy(), kappa=float(kappa[i]))) for i in range(10)])
    assert u32.dtype == np.float64
    np.testing.assert_allclose(u32, u64.numpy(), atol=2e-4)
    with pytest.raises(ValueError, match="dtype"):
        CLFQPController(dtype=torch.float16)
