"""attclf.evaluation.barrier_propagation: the image barrier policy's QP under sampled state and
obstacle estimates -- the plain control at zero variance, obstacle samples that move the control,
reproducible draws, infeasible samples counted, shapes and errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from attclf.clf import AttCLFQPConfig
from attclf.clf.barrier_layer import AttCLFCBFQP
from attclf.evaluation.barrier_propagation import BarrierPropagation
from attclf.policies.barrier import NOMINAL_SIZE, SLOTS, barrier_qp_control
from attclf.policies.heads import HeadOutputs
from attclf.uncertainty import UncertaintyConfig

LAYER = AttCLFCBFQP(AttCLFQPConfig())
TINY = -200.0  # log-variance of an estimate with (numerically) no spread


def heads(B: int = 1, s_o: float = 16.0, d_o: float = 2.5, present: bool = True, v: float = 8.0,
          state_lv: float = TINY, obstacle_lv: float = TINY) -> HeadOutputs:
    """Head outputs ``(B, 1)`` of the image barrier policy: slot 0 holds an obstacle ``s_o`` [m]
    ahead at lateral offset ``d_o`` [m] (if ``present``), the other slots are empty."""
    lead = (B, 1)
    full = lambda x: torch.full(lead, float(x), dtype=torch.float64)  # noqa: E731
    slots = torch.zeros(*lead, SLOTS, 4, dtype=torch.float64)
    slots[..., 2:] = torch.tensor(NOMINAL_SIZE, dtype=torch.float64)
    slots[..., 0, 0], slots[..., 0, 1] = s_o, d_o
    mask = torch.zeros(*lead, SLOTS, dtype=torch.bool)
    mask[..., 0] = present
    per_slot = lambda x: torch.full((*lead, SLOTS), float(x), dtype=torch.float64)  # noqa: E731
    return HeadOutputs(v=full(v), delta=full(0.0), d_mean=full(0.05), d_logvar=full(state_lv), mu_mean=full(0.01),
                       mu_logvar=full(state_lv), kappa_mean=full(0.002), kappa_logvar=full(state_lv - 6),
                       k1=full(1.0), k2=full(1.0), c1=full(1.0),
                       u_ref=torch.tensor([0.5, 0.0], dtype=torch.float64).expand(*lead, 2).clone(),
                       obstacles=slots, obstacle_present=mask, obstacle_s_logvar=per_slot(obstacle_lv),
                       obstacle_d_logvar=per_slot(obstacle_lv), obstacle_logit=per_slot(0.0), p1=per_slot(1.0),
                       p2=per_slot(1.0))


def prop(n: int = 16, seed: int = 0) -> BarrierPropagation:
    return BarrierPropagation(LAYER, UncertaintyConfig(num_samples=n, seed=seed))


def test_with_zero_variance_it_is_the_plain_policys_control():
    h = heads()
    plain, _, infeasible = barrier_qp_control(LAYER, h)
    free, _, _ = barrier_qp_control(LAYER, dataclasses.replace(h, obstacle_present=torch.zeros_like(h.obstacle_present)))
    assert not infeasible.any()
    assert (plain - free).abs().max() > 1e-3  # the barrier row binds: the check below could fail
    for n in (1, 16):
        p = prop(n)
        u = p.control(h)
        assert u.shape == (1, 1, 2)
        np.testing.assert_allclose(u.numpy(), plain.numpy(), rtol=0, atol=1e-9, err_msg=f"N = {n}")
        assert p.last_infeasible is not None and p.last_infeasible.shape == (1, n) and p.num_infeasible == 0


def test_one_sample_is_the_mean_and_draws_nothing():
    p = prop(1)
    before = p.generator.get_state()
    p(heads(state_lv=0.0, obstacle_lv=0.0))
    assert torch.equal(p.generator.get_state(), before)
    np.testing.assert_array_equal(p.last_obstacle_samples[0, 0, 0].numpy(), [16.0, 2.5])


def test_obstacle_samples_move_the_control_when_the_obstacle_is_near():
    # State estimates exact, the obstacle's position uncertain (std 1 m): the control samples spread
    # and the most likely one is not the plain policy's; with the slot empty, nothing spreads.
    near = heads(obstacle_lv=0.0)
    plain, _, _ = barrier_qp_control(LAYER, near)
    p = prop(32)
    res = p(near)
    pos = p.last_obstacle_samples[0, :, 0]
    assert pos.std(0).min() > 0.5 and (pos[:, 0] - 16.0).abs().max() > 1.0
    assert res.control_samples.std(1).max() > 1e-2
    assert (res.u - plain.reshape(1, 2)).abs().max() > 1e-4
    empty = p(heads(obstacle_lv=0.0, present=False))
    assert empty.control_samples.std(1).max() < 1e-9
    assert torch.equal(p.last_obstacle_samples[0, :, 0], torch.tensor([16.0, 2.5]).expand(32, 2).to(torch.float64))
    # Far ahead the same spread changes nothing: the barrier row does not bind.
    far = p(heads(s_o=90.0, obstacle_lv=0.0))
    assert far.control_samples.std(1).max() < 1e-6


def test_draws_are_reproducible_and_follow_the_seed():
    h = heads(state_lv=math.log(0.01), obstacle_lv=0.0)
    a, b = prop(8, seed=3), prop(8, seed=3)
    ua = a(h).control_samples
    assert torch.equal(ua, b(h).control_samples)
    a.reset()
    assert torch.equal(a(h).control_samples, ua)
    assert not torch.equal(prop(8, seed=4)(h).control_samples, ua)


def test_infeasible_samples_are_counted():
    # An obstacle 4 m straight ahead at 15 m/s: no braking keeps the barrier.
    p = prop(8)
    res = p(heads(s_o=4.0, d_o=0.0, v=15.0, obstacle_lv=math.log(0.04)))
    assert p.last_infeasible.all() and p.num_infeasible == 8
    assert torch.isfinite(res.u).all()
    p(heads(s_o=4.0, d_o=0.0, v=15.0))
    assert p.num_infeasible == 16
    p.reset()
    assert p.num_infeasible == 0 and p.last is None


def test_a_batch_of_frames():
    h = heads(B=3, obstacle_lv=0.0)
    p = prop(6)
    u = p.control(h)
    res = p.last
    assert u.shape == (3, 1, 2) and res.control_samples.shape == (3, 6, 2) and res.state_samples.shape == (3, 6, 3)
    assert p.last_obstacle_samples.shape == (3, 6, SLOTS, 2) and p.last_infeasible.shape == (3, 6)
    assert u.dtype == torch.float64
    one = prop(6)
    assert torch.isfinite(one.control(heads(B=1))).all()


def test_bad_input_is_one_clear_error():
    h = heads()
    with pytest.raises(ValueError, match="obstacle_s_logvar"):
        prop()(dataclasses.replace(h, obstacle_s_logvar=None))
    with pytest.raises(ValueError, match=r"\['p1'\]"):
        prop()(dataclasses.replace(h, p1=h.p1[..., :1]))
    with pytest.raises(ValueError, match="not finite"):
        prop()(dataclasses.replace(h, obstacle_d_logvar=torch.full_like(h.obstacle_d_logvar, 1e4)))
    with pytest.raises(ValueError, match="attention k1 must be positive"):
        prop()(dataclasses.replace(h, k1=-h.k1))
    with pytest.raises(TypeError, match="AttCLFCBFQP"):
        BarrierPropagation(object())  # type: ignore[arg-type]
