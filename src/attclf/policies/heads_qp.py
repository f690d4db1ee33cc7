"""The att-CLF QP (Sec. 4.1) on a policy's head outputs: the estimated state ``(d, mu, kappa)``,
the sensors ``(v, delta)``, the attention ``(k1, k2, c1)`` and ``u_ref`` into
:class:`attclf.clf.AttCLFQP`, batched or for one frame."""

from __future__ import annotations

import torch
from torch import Tensor

from attclf.clf import AttCLFQP
from attclf.policies.heads import HeadOutputs

__all__ = ["qp_control", "qp_control_one"]


def qp_control(layer: AttCLFQP, heads: HeadOutputs) -> tuple[Tensor, Tensor]:
    """``layer`` on the estimates ``(d, mu, kappa)``, the sensors ``(v, delta)``, the attention
    and ``u_ref`` of ``heads``: ``u (..., 2)`` and ``slack (...)`` over the heads' leading shape."""
    d, mu, kappa = heads.d_mean, heads.mu_mean, heads.kappa_mean
    k1, k2, c1, u_ref = heads.k1, heads.k2, heads.c1, heads.u_ref
    if d is None or mu is None or kappa is None or k1 is None or k2 is None or c1 is None or u_ref is None:
        missing = [n for n in ("d_mean", "mu_mean", "kappa_mean", "k1", "k2", "c1", "u_ref") if getattr(heads, n) is None]
        raise ValueError(f"the att-CLF QP needs head outputs {missing}, which are None")
    # s does not enter the CLF.
    x = torch.stack((torch.zeros_like(d), d, mu, heads.v, heads.delta), dim=-1)
    attention = torch.stack((k1, k2, c1), dim=-1)
    return layer(x, kappa, attention, u_ref)


def qp_control_one(layer: AttCLFQP, heads: HeadOutputs) -> tuple[float, float, float]:
    """:func:`qp_control` of heads holding one frame, through :meth:`AttCLFQP.solve_one`:
    ``(u_a, u_omega, slack)``."""
    names = ("d_mean", "mu_mean", "v", "delta", "kappa_mean", "k1", "k2", "c1")
    values = [getattr(heads, n) for n in names]
    u_ref = heads.u_ref
    if any(t is None for t in values) or u_ref is None:
        qp_control(layer, heads)  # raises, naming the missing heads
        raise AssertionError("qp_control accepted heads with missing outputs")
    if heads.v.numel() != 1:
        raise ValueError(f"qp_control_one needs heads of one frame, got leading shape {tuple(heads.v.shape)}")
    # one stack and one host copy for the eight scalars (s does not enter the CLF)
    d, mu, v, delta, kappa, k1, k2, c1 = torch.stack(values).view(-1).tolist()
    return layer.solve_one((0.0, d, mu, v, delta), kappa, (k1, k2, c1), u_ref.view(2).tolist())
