"""Tests for attclf.policies.barrier: the att-CLF + CBF policies (state and image), their gains,
slots, the barrier rows they feed, the obstacle losses, checkpoints and the Controller path."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from attclf.control.base import Observation
from attclf.control.cbf_clf_qp import CBFConfig
from attclf.policies import (
    BackboneConfig,
    HeadConfig,
    LearnedPolicy,
    PolicyConfig,
    build_policy,
    policy_inputs,
)
from attclf.policies.barrier import GAIN_FLOOR, SLOTS, barrier_qp_control, observation_slots
from attclf.policies.checkpoint import load_net, save_checkpoint
from attclf.policies.heads_qp import qp_control
from attclf.training.losses import LossConfig, imitation_loss

H, W = 16, 32
STATE, IMAGE = "att_clf_cbf_state", "att_clf_cbf_image"


def _net(kind: str, **heads):
    torch.manual_seed(0)
    return build_policy(PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W),
                                     heads=HeadConfig(**heads)))


def _batch(B: int = 2, T: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch with an obstacle 15-16.5 m ahead (its row binds at 8 m/s) in slot 0 (partly in the lane) and slot 1 empty."""
    g = torch.Generator().manual_seed(seed)
    state = torch.zeros(B, T, 6)
    state[..., 1] = torch.rand(B, T, generator=g) - 0.5
    state[..., 3] = 8.0
    obstacles = torch.zeros(B, T, SLOTS, 4)
    obstacles[..., 0, 0] = 15 + 1.5 * torch.rand(B, T, generator=g)
    obstacles[..., 0, 1] = 1.2 - state[..., 1]
    obstacles[..., 0, 2:] = torch.tensor([2.2, 0.9])
    present = torch.zeros(B, T, SLOTS, dtype=torch.bool)
    present[..., 0] = True
    return {"image": torch.randint(0, 256, (B, T, 3, H, W), generator=g, dtype=torch.uint8), "state": state,
            "control": torch.randn(B, T, 2, generator=g) * 0.3, "valid": torch.ones(B, T, dtype=torch.bool),
            "obstacles": obstacles, "obstacle_present": present}


def _inputs(kind: str, b: dict):
    return policy_inputs(kind, b["state"], b["image"], b["obstacles"], b["obstacle_present"])


def test_untrained_policies_start_at_the_classical_gains_and_stay_above_the_floor():
    net = _net(STATE)
    heads, _ = net.heads(_inputs(STATE, _batch()))
    assert heads.p1.shape == heads.p2.shape == (2, 3, SLOTS)
    cbf = CBFConfig()
    torch.testing.assert_close(heads.p1, torch.full_like(heads.p1, cbf.p1))
    torch.testing.assert_close(heads.p2, torch.full_like(heads.p2, cbf.p2))
    from attclf.policies.barrier import GAIN_RATIO, _gains

    raw = torch.tensor([-1e3, -1.0, 0.0, 1.0, 50.0])
    band, floor = _gains(raw, 1.0, "band"), _gains(raw, 1.0, "floor")
    assert torch.all((band >= 1.0 / GAIN_RATIO) & (band <= GAIN_RATIO)) and float(band[2]) == 1.0
    assert torch.all(torch.diff(band) >= 0) and torch.all(torch.diff(floor) > 0)
    assert float(floor.min()) >= GAIN_FLOOR and float(floor[2]) == pytest.approx(1.0) and float(floor[-1]) > 50
    heads, _ = _net(STATE, attention="floor").heads(_inputs(STATE, _batch()))
    torch.testing.assert_close(heads.p2, torch.full_like(heads.p2, cbf.p2))


def test_state_policy_rows_bind_only_for_present_slots():
    """With no slot present the control is the att-CLF QP's on the same heads; with an obstacle
    ahead it changes, and the state policy never reads the camera."""
    net, b = _net(STATE), _batch()
    inputs = _inputs(STATE, b)
    assert inputs.image is None and inputs.obstacles is not None
    heads, _ = net.heads(inputs)
    empty = dataclasses.replace(heads, obstacle_present=torch.zeros_like(heads.obstacle_present))
    u_plain = qp_control(net.qp, empty)[0]
    torch.testing.assert_close(barrier_qp_control(net.qp, empty)[0], u_plain)
    u, _, infeasible = barrier_qp_control(net.qp, heads)
    assert not bool(infeasible.any()) and (u - u_plain).abs().max() > 1e-3
    with pytest.raises(ValueError, match="obstacle slots of an obstacle dataset"):
        policy_inputs(STATE, b["state"], None)


def test_image_policy_estimates_slots_and_is_trained_on_their_truths():
    """The image policy's obstacle heads are blind to the sensors without
    sensors_to_estimates; its loss has the obstacle NLL over present slots and the presence
    cross-entropy over all, and both reach the obstacle heads' weights."""
    net, b = _net(IMAGE, sensors_to_estimates=False), _batch()
    inputs = _inputs(IMAGE, b)
    assert inputs.obstacles is None and inputs.state is None  # the truths are only the loss's
    out = net(inputs)
    h = out.heads
    assert h.obstacles.shape == (2, 3, SLOTS, 4) and h.obstacle_s_logvar.shape == (2, 3, SLOTS)
    mask = net.mlp.input_mask.view(len(net.mlp.names), -1, net.mlp.first.in_features)
    k = net.mlp.names.index("obstacle_s")
    assert float(mask[k, :, -2:].abs().sum()) == 0 and float(mask[net.mlp.names.index("p1"), :, -2:].sum()) > 0
    for state_mean in ("nll", "l2"):
        terms = imitation_loss(out, b, LossConfig(state_mean=state_mean))
        assert {"obstacle_nll", "presence"} <= set(terms) and ("obstacle_l2" in terms) == (state_mean == "l2")
    net.zero_grad()
    terms = imitation_loss(net(inputs), b)
    (terms["obstacle_nll"] + terms["presence"]).backward()
    assert net.mlp.weights[-1].grad[k].abs().sum() > 0
    # a far-off estimate of an absent slot costs no NLL: only present slots are compared
    moved = dict(b, obstacles=b["obstacles"].clone())
    moved["obstacles"][..., 1, :2] = 500.0
    torch.testing.assert_close(imitation_loss(out, moved)["obstacle_nll"], imitation_loss(out, b)["obstacle_nll"])


@pytest.mark.parametrize("kind", [STATE, IMAGE])
def test_checkpoint_round_trip_and_controller_path(kind, tmp_path):
    net = _net(kind)
    save_checkpoint(tmp_path / "p.pt", net)
    loaded = load_net(tmp_path / "p.pt", kind)
    policy = LearnedPolicy(loaded)
    assert policy.reads == ("state" if kind == STATE else "image")
    truths = np.array([[25.0, 1.6, 2.2, 0.9], [-40.0, -1.5, 2.2, 0.9]])
    img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    o = Observation(state=np.array([5.0, 0.2, 0.0, 8.0, 0.0]), kappa=0.0, image=img,
                    obstacles=truths if kind == STATE else None)
    u = policy.act(o)
    assert u.shape == (2,) and np.all(np.isfinite(u))
    # the evaluation's gate: the state kind reads the obstacle truths, the image kind never does
    from attclf.sim.observation import gate

    seen = gate(dataclasses.replace(o, obstacles=truths), policy.reads).obstacles
    assert (seen is None) == (kind == IMAGE)
    # the batched path gives the same control for the same frame
    with torch.no_grad():
        heads, _ = loaded.heads(policy.inputs(o))
        np.testing.assert_allclose(u, loaded.control(heads).reshape(2).double().numpy(), rtol=1e-6, atol=1e-6)


def test_observation_slots_are_relative_and_drop_passed_obstacles():
    truths = np.array([[-40.0, -1.5, 2.2, 0.9], [25.0, 1.6, 2.2, 0.9], [90.0, -1.4, 0.2, 0.2]])
    one = Observation(state=np.array([5.0, 0.2, 0.0, 8.0, 0.0]), kappa=0.0, obstacles=truths)
    slots, present = observation_slots(one, 1)
    np.testing.assert_allclose(slots[0], [[20.0, 1.4, 2.2, 0.9], [85.0, -1.6, 0.2, 0.2]])
    assert present.all()
    two = Observation(state=np.array([[5.0, 0.2, 0.0, 8.0, 0.0], [100.0, 0.0, 0.0, 8.0, 0.0]]), kappa=np.zeros(2),
                      obstacles=[truths, truths])
    slots, present = observation_slots(two, 2)
    assert present[1].tolist() == [False, False] and np.all(slots[1] == 0)
    assert observation_slots(Observation(state=one.state, kappa=0.0), 1)[1].sum() == 0
