"""Exporting the regular policy (not :class:`attclf.export.PolicyStep`) must never give a graph
that silently answers a constant: its QP runs on the host (the compiled kernel, and the layer's
input check reads tensors as Python bools), so both ONNX exporters must raise, and say why.

Should an exporter one day trace through, these tests fail, and whether the graph reproduces
the policy on new inputs must be checked before accepting it."""

import dataclasses
import io

import pytest
import torch
from torch import nn
from torch.fx.experimental.symbolic_shapes import GuardOnDataDependentSymNode

from attclf.policies import PolicyInputs, build_policy

from .test_step import tiny_net


class PlainStatePolicy(nn.Module):
    """``state (B, 5) -> u (B, 2)`` through the policy's own forward (its regular QP path)."""

    def __init__(self, check: bool = True) -> None:
        super().__init__()
        net = tiny_net("att_clf_state")
        self.net = build_policy(dataclasses.replace(net.config, check=check)).eval()
        self.net.load_state_dict(net.state_dict())

    def forward(self, state):
        s = state.unsqueeze(1)
        return self.net(PolicyInputs(sensors=s[..., 2:4], state=s)).u[:, 0]


def _states(seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, 5, generator=g) * torch.tensor([0.5, 0.1, 3.0, 0.1, 0.02]) + torch.tensor([0, 0, 10.0, 0, 0])


def _chain(error: BaseException) -> list[BaseException]:
    """``error`` and its causes, outermost first."""
    out = [error]
    while (cause := out[-1].__cause__ or out[-1].__context__) is not None and len(out) < 20:
        out.append(cause)
    return out


@pytest.mark.parametrize("check", [True, False])
def test_torchscript_onnx_export_of_the_plain_policy_raises_naming_tensor_solve(check):
    """The TorchScript tracer runs the forward eagerly; solve_qp refuses to be traced."""
    with torch.no_grad(), pytest.raises(RuntimeError, match=r"cannot be traced by torch\.jit\.trace; use "
                                                            r"attclf\.qp\.tensor_solve"):
        torch.onnx.export(PlainStatePolicy(check).eval(), (_states(0),), io.BytesIO(), dynamo=False)


def test_dynamo_onnx_export_of_the_plain_policy_raises_naming_tensor_solve():
    """Without the layer's input check, torch.export reaches solve_qp, which refuses it."""
    with torch.no_grad(), pytest.raises(torch.onnx.OnnxExporterError) as info:
        torch.onnx.export(PlainStatePolicy(check=False).eval(), (_states(0),), dynamo=True, verbose=False)
    reasons = [e for e in _chain(info.value) if isinstance(e, RuntimeError) and
               "cannot be traced by torch.onnx.export; use attclf.qp.tensor_solve" in str(e)]
    assert reasons, f"the export failed for another reason: {[type(e).__name__ for e in _chain(info.value)]}"


def test_dynamo_onnx_export_of_the_checked_plain_policy_stops_at_the_input_check():
    """With the input check (the default), torch.export stops earlier, at the check's Python
    ``bool`` of a tensor: a data-dependent branch, which torch.export cannot trace (a torch
    limitation, and here the intended outcome: no graph)."""
    with torch.no_grad(), pytest.raises(torch.onnx.OnnxExporterError) as info:
        torch.onnx.export(PlainStatePolicy(check=True).eval(), (_states(0),), dynamo=True, verbose=False)
    assert any(isinstance(e, GuardOnDataDependentSymNode) for e in _chain(info.value)), \
        f"the export failed for another reason: {[type(e).__name__ for e in _chain(info.value)]}"
