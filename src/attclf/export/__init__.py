"""Deployable trained policies: one ONNX graph and one ``torch.export`` program per policy,
the CLF-QP inside as pure tensor ops, the LSTM memory as explicit inputs and outputs.

See ``docs/export.md``.
"""

from attclf.export.pipeline import ExportConfig, ExportError, ExportResult, export_policy
from attclf.export.step import ImagePolicyStep, PolicyStep, StatePolicyStep, policy_step
from attclf.export.verify import Check

__all__ = ["Check", "ExportConfig", "ExportError", "ExportResult", "ImagePolicyStep", "PolicyStep", "StatePolicyStep",
           "export_policy", "policy_step"]
