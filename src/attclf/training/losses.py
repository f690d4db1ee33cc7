"""Imitation losses of Sec. 5.2, masked by the dataset's ``valid`` flags.

* control: L2 between the policy's control (the QP output for CLF policies) and the expert's,
  each component divided by its actuator bound so u_a [m/s^2] (bound 7) does not drown
  u_omega [rad/s] (bound 1);
* state: the Gaussian negative log-likelihood of Kendall & Gal (2017) for d, mu, kappa,
  ``0.5 (exp(-s) (y - m)^2 + s)`` with ``s`` the log-variance, in standardized units
  (``state_mean="nll"``); or (``state_mean="l2"``) an L2 on the means in units of the data's
  spread plus that NLL around the *detached* mean, which then fits only the variance;
* auxiliary: L2 on the v, delta estimates, standardized;
* obstacles (the image barrier policy): the Gaussian NLL (or ``state_mean="l2"``'s split) of
  each present slot's ``s_o - s``, ``d_o - d`` estimate against the dataset's truths, in the
  units of :data:`attclf.policies.barrier.OBSTACLE_SCALING`, plus the binary cross-entropy of
  the presence logits over every slot; weighted by ``nll``.

Every term is a mean over valid frames (and over its components). Frames with ``valid =
False`` contribute nothing and their (possibly NaN) labels never enter an arithmetic op.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from attclf.dynamics import VehicleParams
from attclf.policies.barrier import OBSTACLE_SCALING
from attclf.policies.heads import HeadOutputs, StateScaling
from attclf.policies.policies import PolicyOutput

# Columns of the dataset's state (s, d, mu, v, delta, kappa).
_D, _MU, _V, _DELTA, _KAPPA = 1, 2, 3, 4, 5


@dataclass(frozen=True)
class LossConfig:
    """Weights of the imitation loss terms.

    Attributes:
        control: weight of the control L2 (through the QP for CLF policies).
        nll: weight of the Gaussian negative log-likelihood of d, mu, kappa.
        aux: weight of the auxiliary L2 on v, delta.
        state_mean: how the Gaussian means of d, mu, kappa are fitted. ``nll``: through the
            NLL itself, whose gradient on the mean is scaled by ``exp(-logvar)``: once the
            variance has grown to the data's spread the mean gets almost no push, and a
            small training settles on the sensor shortcut (docs/policies.md). ``l2``: an L2
            on the means, each divided by ``mean_scale``, plus the NLL around the detached
            mean for the variances (the weight ``nll`` applies to both).
        mean_scale: spread (std) of ``(d, mu, kappa)`` in the training data [m, rad, 1/m],
            the units of the ``l2`` mean loss; ``None``: measured on the training set when
            training starts (:func:`attclf.training.fit` stores the measured values in the run's
            config).
    """

    control: float = 1.0
    nll: float = 1.0
    aux: float = 1.0
    state_mean: Literal["nll", "l2"] = "nll"
    mean_scale: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("control", "nll", "aux"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"LossConfig.{name} must be finite and >= 0, got {value!r}")
        if self.state_mean not in ("nll", "l2"):
            raise ValueError(f"LossConfig.state_mean must be 'nll' or 'l2', got {self.state_mean!r}")
        if self.mean_scale is not None and (len(self.mean_scale) != 3 or not all(
                math.isfinite(x) and x > 0 for x in self.mean_scale)):
            raise ValueError(f"LossConfig.mean_scale must be three positive spreads, got {self.mean_scale!r}")


def _masked_mean(per_frame: Tensor | float, mask: Tensor) -> Tensor:
    return torch.where(mask, per_frame, 0.0).sum() / mask.sum().clamp(min=1)


def imitation_loss(out: PolicyOutput, batch: dict[str, Tensor], cfg: LossConfig = LossConfig(),
                   scaling: StateScaling = StateScaling(), params: VehicleParams = VehicleParams()
                   ) -> dict[str, Tensor]:
    """Loss terms for one batch.

    Args:
        out: the policy's output, ``u (B, T, 2)`` and its heads.
        batch: ``state (B, T, 6)``, ``control (B, T, 2)``, ``valid (B, T)`` (dataset schema).

    Returns:
        scalar tensors ``loss`` (the weighted sum) and ``control``, plus ``nll`` and ``aux``
        where the policy has those heads (and ``mean_l2`` with ``state_mean="l2"``); all
        means over valid frames.
    """
    valid = batch["valid"].to(torch.bool)
    state, target = batch["state"], batch["control"]
    if valid.shape != out.u.shape[:-1] or target.shape != out.u.shape:
        raise ValueError(f"batch valid {tuple(valid.shape)} / control {tuple(target.shape)} do not match the "
                         f"policy's control {tuple(out.u.shape)}")
    u_max = torch.tensor([params.u_a_max, params.u_omega_max], dtype=out.u.dtype, device=out.u.device)
    target = torch.where(valid.unsqueeze(-1), target.to(out.u.dtype), 0.0)
    terms = {"control": _masked_mean((((out.u - target) / u_max) ** 2).mean(-1), valid)}
    loss = cfg.control * terms["control"]
    h: HeadOutputs = out.heads
    if h.d_logvar is not None:
        nll: Tensor | float = 0.0
        l2: Tensor | float = 0.0
        split = cfg.state_mean == "l2"
        for i, (name, col) in enumerate((("d", _D), ("mu", _MU), ("kappa", _KAPPA))):
            _offset, scale = getattr(scaling, name)
            mean, logvar = getattr(h, name + "_mean"), getattr(h, name + "_logvar")
            y = state[..., col].to(mean.dtype)
            s = logvar - 2 * math.log(scale)
            r = (y - (mean.detach() if split else mean)) / scale
            nll = nll + 0.5 * (torch.exp(-s) * r**2 + s)
            if split:
                spread = cfg.mean_scale[i] if cfg.mean_scale is not None else scale
                l2 = l2 + ((y - mean) / spread) ** 2
        terms["nll"] = _masked_mean(nll / 3, valid)
        loss = loss + cfg.nll * terms["nll"]
        if split:
            terms["mean_l2"] = _masked_mean(l2 / 3, valid)
            loss = loss + cfg.nll * terms["mean_l2"]
    if h.obstacle_s_logvar is not None:
        obstacle_terms = _obstacle_loss(h, batch, valid, cfg.state_mean == "l2")
        terms.update(obstacle_terms)
        loss = loss + cfg.nll * sum(obstacle_terms.values())
    if h.v_hat is not None:
        aux: Tensor | float = 0.0
        for name, col, est in (("v", _V, h.v_hat), ("delta", _DELTA, h.delta_hat)):
            if est is None:
                raise ValueError(f"the auxiliary loss needs head output {name}_hat, which is None")
            scale = getattr(scaling, name)[1]
            aux = aux + ((state[..., col].to(est.dtype) - est) / scale) ** 2
        terms["aux"] = _masked_mean(aux / 2, valid)
        loss = loss + cfg.aux * terms["aux"]
    terms["loss"] = loss
    return terms


def _obstacle_loss(h: HeadOutputs, batch: dict[str, Tensor], valid: Tensor, split: bool) -> dict[str, Tensor]:
    """``obstacle_nll`` (and ``obstacle_l2`` with ``split``) over the present slots of the valid
    frames and ``presence`` (cross-entropy) over every slot of them (module docstring)."""
    if "obstacles" not in batch or "obstacle_present" not in batch:
        raise ValueError("the obstacle heads' loss needs the batch's obstacles and obstacle_present "
                         "(an obstacle dataset: attclf generate --obstacles true)")
    assert h.obstacles is not None and h.obstacle_d_logvar is not None and h.obstacle_logit is not None
    truth, present = batch["obstacles"], batch["obstacle_present"].to(torch.bool)
    seen = valid.unsqueeze(-1) & present  # (B, T, K)
    nll: Tensor | float = 0.0
    l2: Tensor | float = 0.0
    for col, name, logvar in ((0, "s", h.obstacle_s_logvar), (1, "d", h.obstacle_d_logvar)):
        assert logvar is not None
        scale = OBSTACLE_SCALING[name][1]
        mean = h.obstacles[..., col]
        y = torch.where(seen, truth[..., col].to(mean.dtype), 0.0)
        r = (y - (mean.detach() if split else mean)) / scale
        z = logvar - 2 * math.log(scale)
        nll = nll + 0.5 * (torch.exp(-z) * r**2 + z)
        if split:
            l2 = l2 + ((y - mean) / scale) ** 2
    out = {"obstacle_nll": _masked_mean(nll / 2, seen)}
    if split:
        out["obstacle_l2"] = _masked_mean(l2 / 2, seen)
    every = valid.unsqueeze(-1).expand_as(present)
    bce = F.binary_cross_entropy_with_logits(h.obstacle_logit, present.to(h.obstacle_logit.dtype), reduction="none")
    out["presence"] = _masked_mean(bce, every)
    return out
