"""Tests for attclf.policies.controller: LearnedPolicy.act (the QP of one frame on floats,
PolicyNet.control_one) against the policy's batched forward, frame by frame."""

import numpy as np
import pytest
import torch

from attclf.control.base import Observation
from attclf.policies import POLICY_KINDS, BackboneConfig, LearnedPolicy, PolicyConfig, build_policy
from attclf.policies.heads_qp import qp_control, qp_control_one

H, W = 16, 32


def net_with_varied_heads(kind: str, qp_dtype: str = "float64"):
    """A small policy whose attention and u_ref heads move with the input (a fresh one starts
    at the nominal attention: zero last layers)."""
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind=kind, backbone=BackboneConfig(height=H, width=W), qp_dtype=qp_dtype))
    with torch.no_grad():
        for W_last, b_last in zip(net.mlp.weights[-1:], net.mlp.biases[-1:]):
            W_last.normal_(0, 0.5)
            b_last.normal_(0, 0.5)
    return net.eval()


def observations(n: int, seed: int) -> list[Observation]:
    rng = np.random.default_rng(seed)
    return [Observation(state=np.array([0.0, rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3), rng.uniform(4, 12),
                                        rng.uniform(-0.4, 0.4)]), kappa=rng.uniform(-0.05, 0.05),
                        image=rng.integers(0, 256, (H, W, 3), dtype=np.uint8)) for _ in range(n)]


@pytest.mark.parametrize("qp_dtype", ["float64", "float32"])
@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_act_is_the_forward_frame_by_frame(kind, qp_dtype):
    """act's controls are those of net.heads + net.control (the general path), carrying the LSTM
    memory alike, to one float32 ulp (the heads are float32, and so is the general path's u)."""
    net = net_with_varied_heads(kind, qp_dtype)
    policy = LearnedPolicy(net)
    hidden = None
    got, ref = [], []
    for o in observations(40, seed=1):
        got.append(policy.act(o))
        with torch.inference_mode():
            heads, hidden = net.heads(policy.inputs(o), hidden)
            ref.append(net.control(heads).reshape(2).numpy())
    got_, ref_ = np.array(got), np.array(ref)
    assert got_.dtype == np.float64 and ref_.dtype == np.float32
    np.testing.assert_array_max_ulp(got_.astype(np.float32), ref_, maxulp=1)
    assert np.array_equal(got_, got_.astype(np.float32))  # rounded as the general path's u is
    assert np.ptp(got_[:, 1]) > 0.01  # the frames ask for different steering


def test_qp_control_one_is_qp_control_of_one_frame():
    net = net_with_varied_heads("att_clf_state")
    policy = LearnedPolicy(net)
    for o in observations(20, seed=2):
        with torch.inference_mode():
            heads, _ = net.heads(policy.inputs(o))
            u, slack = qp_control(net.qp, heads.map(lambda t: t.double()))
        one = qp_control_one(net.qp, heads)
        np.testing.assert_allclose(one, (*u.reshape(2).tolist(), float(slack)), rtol=1e-11, atol=1e-11)
    with pytest.raises(ValueError, match="one frame"):
        qp_control_one(net.qp, heads.map(lambda t: t.expand(2, 1)))
    heads.k1 = None
    with pytest.raises(ValueError, match="k1"):
        qp_control_one(net.qp, heads)
