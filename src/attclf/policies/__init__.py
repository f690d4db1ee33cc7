"""Learned lane-keeping policies (Sec. 5.2): CNN+LSTM backbone, heads, the att-CLF QP layer.

See ``docs/policies.md``.
"""

from attclf.policies.backbone import CNNLSTM, BackboneConfig, ConvEncoder, auto_strides
from attclf.policies.controller import LearnedPolicy
from attclf.policies.heads import HeadConfig, HeadOutputs, MultiHeadMLP, StateScaling
from attclf.policies.policies import (
                                      E2ECLF,
                                      IMAGE_KINDS,
                                      POLICY_KINDS,
                                      VE2E,
                                      AttCLFImage,
                                      AttCLFState,
                                      E2ECLFURef,
                                      PolicyConfig,
                                      PolicyInputs,
                                      PolicyKind,
                                      PolicyNet,
                                      PolicyOutput,
                                      build_policy,
                                      policy_inputs,
)

__all__ = [
                                      "CNNLSTM",
                                      "E2ECLF",
                                      "IMAGE_KINDS",
                                      "POLICY_KINDS",
                                      "VE2E",
                                      "AttCLFImage",
                                      "AttCLFState",
                                      "BackboneConfig",
                                      "ConvEncoder",
                                      "E2ECLFURef",
                                      "HeadConfig",
                                      "HeadOutputs",
                                      "LearnedPolicy",
                                      "MultiHeadMLP",
                                      "PolicyConfig",
                                      "PolicyInputs",
                                      "PolicyKind",
                                      "PolicyNet",
                                      "PolicyOutput",
                                      "StateScaling",
                                      "auto_strides",
                                      "build_policy",
                                      "policy_inputs",
]
