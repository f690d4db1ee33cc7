"""Uncertainty propagation (Sec. 4.2) through the image barrier policy's QP (``att-clf-cbf-image+up``).

The image barrier policy (:class:`attclf.policies.barrier.AttCLFCBFImage`) estimates, besides
``(d, mu, kappa)``, each obstacle slot's position ``(s_o - s, d_o - d)`` as a Gaussian. Per frame,
:class:`BarrierPropagation`

1. draws ``N`` samples of ``(d, mu, kappa)`` as :func:`attclf.uncertainty.propagate` does (the
   same generator, draws and singularity redraws), then, from the same generator, ``N``
   samples of each slot's ``(s_o - s, d_o - d)`` from its Gaussian (standard-normal draws
   ``(B, N, K, 2)``; ``N = 1``: the means, no draw);
2. solves the ``B*N`` barrier QPs (:class:`attclf.clf.barrier_layer.AttCLFCBFQP`, the
   network's own layer) as one batch, with the network's attention ``(k1, k2, c1)``,
   ``u_ref`` and barrier gains ``(p1, p2)`` repeated over the samples; which slots are present
   (presence probability > 0.5) and the nominal obstacle size are not sampled;
3. picks the most likely control with the KDE of eqs. 10-11 (:func:`attclf.uncertainty.propagate`).

A sample whose hard barrier rows admit no control is solved relaxed (as the plain policy's
frames are) and enters the KDE with that control; it is counted in :attr:`BarrierPropagation.last_infeasible`
and :attr:`BarrierPropagation.num_infeasible`.

It lives here, not in :mod:`attclf.uncertainty`, because it needs the policy's barrier QP
(:func:`attclf.policies.barrier.barrier_qp_control`), a package of the same layer.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from attclf.clf.barrier_layer import AttCLFCBFQP
from attclf.dynamics import VehicleParams
from attclf.policies.barrier import barrier_qp_control
from attclf.policies.heads import HeadOutputs
from attclf.state import CONTROL_DIM
from attclf.uncertainty import Prior, PropagationResult, UncertaintyConfig, propagate
from attclf.uncertainty.config import SD, SKAPPA, SMU

__all__ = ["BarrierPropagation"]

_STATE = (("d_mean", "d_logvar"), ("mu_mean", "mu_logvar"), ("kappa_mean", "kappa_logvar"))
_PER_FRAME = ("v", "delta", "k1", "k2", "c1")
_PER_SLOT = ("obstacle_s_logvar", "obstacle_d_logvar", "p1", "p2")


class BarrierPropagation:
    """Stateful uncertainty propagation of the image barrier policy: a seeded generator and its QP layer.

    ``prop(heads)`` takes :class:`attclf.policies.heads.HeadOutputs` of the image barrier policy
    (leading shape ``(...)``, e.g. ``(1, 1)`` at a control step) and returns a
    :class:`~attclf.uncertainty.PropagationResult` batched over the flattened leading
    dimensions (``B``); :meth:`control` returns ``u (..., 2)``. The interface is
    :class:`attclf.uncertainty.UncertaintyPropagation`'s (``generator``, :meth:`reset`,
    :attr:`last`), so the evaluation wrappers and the lockstep runner drive either.

    Args:
        layer: the policy's barrier QP (``net.qp``).
        cfg: propagation options (``cfg.seed`` seeds the generator).
        prior: unnormalized control density, uniform if None.
        params: vehicle parameters (singularity margin, actuator bounds).
        dtype: precision of sampling and KDE (the layer solves in its own dtype).

    Attributes:
        last_obstacle_samples: ``(B, N, K, 2)`` the last call's ``(s_o - s, d_o - d)`` [m]
            samples (absent slots: their means; they get no row).
        last_infeasible: ``(B, N)`` bool, the last call's samples whose hard rows had no solution.
        num_infeasible: infeasible samples since :meth:`reset`.
    """

    def __init__(self, layer: AttCLFCBFQP, cfg: UncertaintyConfig = UncertaintyConfig(), prior: Prior | None = None,
                 *, params: VehicleParams = VehicleParams(), dtype: torch.dtype = torch.float64) -> None:
        if not isinstance(layer, AttCLFCBFQP):
            raise TypeError(f"BarrierPropagation needs the policy's AttCLFCBFQP layer, got {type(layer).__name__}")
        self.layer, self.cfg, self.prior, self.params, self.dtype = layer, cfg, prior, params, dtype
        self.generator = torch.Generator()
        self.last: PropagationResult | None = None
        self.last_obstacle_samples: Tensor | None = None
        self.last_infeasible: Tensor | None = None
        self.num_infeasible = 0
        self.reset()

    def reset(self) -> None:
        """Reseed and clear the counts, so an episode replays exactly."""
        self.generator.manual_seed(self.cfg.seed)
        self.last, self.last_obstacle_samples, self.last_infeasible = None, None, None
        self.num_infeasible = 0

    def __call__(self, heads: HeadOutputs) -> PropagationResult:
        names = [n for pair in _STATE for n in pair] + [*_PER_FRAME, "u_ref", "obstacles", "obstacle_present",
                                                        *_PER_SLOT]
        missing = [n for n in names if getattr(heads, n, None) is None]
        if missing:
            raise ValueError(f"barrier uncertainty propagation needs head outputs {missing}, which are missing or None")
        get = lambda n: getattr(heads, n).detach().to(device="cpu", dtype=self.dtype)  # noqa: E731
        lead = heads.d_mean.shape  # type: ignore[union-attr]
        obstacles = get("obstacles")
        K = obstacles.shape[-2] if obstacles.ndim >= 2 else -1
        B = lead.numel()
        wrong = [n for n in names if getattr(heads, n).shape != _shape(n, lead, K)]
        if wrong:
            raise ValueError(f"head outputs {wrong} do not fit d_mean's leading shape {tuple(lead)} with K = {K} "
                             f"slots (obstacles (..., K, 4), u_ref (..., 2), per-slot fields (..., K))")
        present = heads.obstacle_present.detach().cpu().reshape(B, K).to(torch.bool)  # type: ignore[union-attr]
        rel = obstacles.reshape(B, K, 4)
        log_var = torch.stack((get("obstacle_s_logvar"), get("obstacle_d_logvar")), dim=-1).reshape(B, K, 2)
        std = torch.exp(0.5 * log_var)
        if not bool(torch.isfinite(std[present]).all() & torch.isfinite(rel[present]).all()):
            raise ValueError("a present obstacle slot's position estimate or exp(0.5 * log_var) is not finite")
        per = {n: get(n).reshape(B) for n in _PER_FRAME}
        fixed = dict(per, u_ref=get("u_ref").reshape(B, CONTROL_DIM), obstacle_present=present,
                     p1=get("p1").reshape(B, K), p2=get("p2").reshape(B, K))

        def solve(states: Tensor) -> Tensor:  # (B, N, 3) -> (B, N, 2)
            N = states.shape[1]
            mean_pos = rel[:, None, :, :2].expand(B, N, K, 2)
            if N == 1:
                pos = mean_pos
            else:  # drawn after the state samples, from the same generator
                noise = torch.randn((B, N, K, 2), generator=self.generator, dtype=self.dtype)
                pos = torch.where(present[:, None, :, None], mean_pos + std[:, None] * noise, mean_pos)
            rep: Any = lambda t: t.repeat_interleave(N, dim=0)  # noqa: E731
            flat = states.to(self.dtype).reshape(B * N, 3)
            size = rel[:, None, :, 2:].expand(B, N, K, 2)
            samples = HeadOutputs(d_mean=flat[:, SD], mu_mean=flat[:, SMU], kappa_mean=flat[:, SKAPPA],
                                  obstacles=torch.cat((pos, size), dim=-1).reshape(B * N, K, 4),
                                  **{n: rep(t) for n, t in fixed.items()})
            u, _, infeasible = barrier_qp_control(self.layer, samples)
            self.last_obstacle_samples = pos
            self.last_infeasible = infeasible.reshape(B, N)
            self.num_infeasible += int(infeasible.sum())
            return u.reshape(B, N, CONTROL_DIM).to(self.dtype)

        mean = torch.stack([get(m).reshape(B) for m, _ in _STATE], dim=-1)
        state_log_var = torch.stack([get(lv).reshape(B) for _, lv in _STATE], dim=-1)
        self.last = propagate(mean.numpy(), state_log_var.numpy(), per["v"].numpy(), per["delta"].numpy(),
                              per["k1"].numpy(), per["k2"].numpy(), per["c1"].numpy(), fixed["u_ref"].numpy(),
                              self.cfg, self.generator, prior=self.prior, params=self.params, solver=solve)
        return self.last

    def control(self, heads: HeadOutputs) -> Tensor:
        """``u (..., 2)`` over the heads' leading dimensions, in the dtype of ``heads.d_mean``;
        the full result stays in :attr:`last`."""
        u = self(heads).u
        ref = heads.d_mean
        assert ref is not None  # checked by __call__
        return u.to(ref.dtype).reshape(*ref.shape, CONTROL_DIM)


def _shape(name: str, lead: torch.Size, K: int) -> tuple[int, ...]:
    """The shape field ``name`` must have over the leading shape ``lead`` with ``K`` slots."""
    if name == "obstacles":
        return (*lead, K, 4)
    if name == "u_ref":
        return (*lead, CONTROL_DIM)
    if name in _PER_SLOT or name == "obstacle_present":
        return (*lead, K)
    return tuple(lead)
