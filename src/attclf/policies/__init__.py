"""Learned lane-keeping policies (Sec. 5.2): CNN+LSTM backbone, heads, the att-CLF QP layer.

See ``docs/policies.md``.
"""

from attclf.policies.backbone import CNNLSTM, BackboneConfig, ConvEncoder, auto_strides
from attclf.policies.heads import HeadConfig, HeadOutputs, MultiHeadMLP, StateScaling
from attclf.policies.controller import LearnedPolicy
from attclf.policies.policies import (IMAGE_KINDS, POLICY_KINDS, AttCLFImage, AttCLFState, E2ECLF, E2ECLFURef,
                                      PolicyConfig, PolicyInputs, PolicyKind, PolicyNet, PolicyOutput,
                                      VE2E, build_policy, policy_inputs)

__all__ = [
    "CNNLSTM", "BackboneConfig", "ConvEncoder", "auto_strides", "HeadConfig",
    "HeadOutputs", "MultiHeadMLP", "StateScaling", "IMAGE_KINDS", "POLICY_KINDS", "AttCLFImage", "AttCLFState",
    "E2ECLF", "E2ECLFURef", "LearnedPolicy", "PolicyConfig", "PolicyInputs", "PolicyKind", "PolicyNet",
    "PolicyOutput", "VE2E", "build_policy", "policy_inputs",
]
