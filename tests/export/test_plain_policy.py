"""Exporting the regular policy (not :class:`attclf.export.PolicyStep`) must never give a graph
that silently answers a constant: it either reproduces the policy or raises."""

import io

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import nn

from attclf.policies import PolicyInputs

from .test_step import tiny_net


class PlainStatePolicy(nn.Module):
    """``state (B, 5) -> u (B, 2)`` through the policy's own forward (its regular QP path)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = tiny_net("att_clf_state")

    def forward(self, state):
        s = state.unsqueeze(1)
        return self.net(PolicyInputs(sensors=s[..., 2:4], state=s)).u[:, 0]


def _states(seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, 5, generator=g) * torch.tensor([0.5, 0.1, 3.0, 0.1, 0.02]) + torch.tensor([0, 0, 10.0, 0, 0])


@pytest.mark.parametrize("dynamo", [False, True])
def test_onnx_export_of_the_plain_policy_is_right_or_raises(dynamo):
    policy = PlainStatePolicy().eval()
    buf = io.BytesIO()
    try:
        with torch.no_grad():
            if dynamo:
                torch.onnx.export(policy, (_states(0),), dynamo=True, verbose=False).save(buf)  # type: ignore[union-attr]
            else:
                torch.onnx.export(policy, (_states(0),), buf, dynamo=False)
    except Exception:
        return
    session = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    assert len(session.get_inputs()) == 1, "the exported plain policy ignores its input: a baked-in constant"
    new = _states(1)
    with torch.no_grad():
        ref = policy(new).numpy()
    got = session.run(None, {session.get_inputs()[0].name: new.numpy()})[0]
    assert np.abs(got - ref).max() <= 1e-5, "the exported plain policy answers something else (a baked-in constant?)"
