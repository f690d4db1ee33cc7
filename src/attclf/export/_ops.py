"""The math namespace of the exported CLF terms (for :func:`attclf.clf.lane_keeping_terms`).

onnxruntime has no float64 ``Tan`` or ``Atan`` kernel, and the CLF terms and the QP run in
float64. ``tan = sin / cos`` is exact to round-off; ``atan`` starts from the float32 kernel
(error ~1e-7) and takes two Newton steps on ``sin(y) - x cos(y) = 0`` in float64 (the error
squares at each step), which lands within a few ulp of ``torch.atan``.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch
from torch import Tensor


def _tan(x: Tensor) -> Tensor:
    return torch.sin(x) / torch.cos(x)


def _atan(x: Tensor) -> Tensor:
    if x.dtype != torch.float64:
        return torch.atan(x)
    y = torch.atan(x.to(torch.float32)).to(torch.float64)
    for _ in range(2):
        s, c = torch.sin(y), torch.cos(y)
        y = y - (s - x * c) / (c + x * s)
    return y


EXPORT_OPS = SimpleNamespace(sin=torch.sin, cos=torch.cos, tan=_tan, atan=_atan)
