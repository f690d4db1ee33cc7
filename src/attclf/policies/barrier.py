"""The att-CLF with a control barrier per obstacle: the obstacle extension's learned policies.

===================== ======================== ================================================
kind                  input                    control
===================== ======================== ================================================
``att_clf_cbf_state`` true (d, mu, v, delta,   MLP -> attention, u_ref and each slot's HOCBF
                      kappa) and the obstacle  gains (p1, p2) -> att-CLF QP with one hard
                      slots' truths            barrier row per obstacle
``att_clf_cbf_image`` image, (v, delta)        CNN+LSTM -> estimates of d, mu, kappa and of each
                                               slot's (s_o - s, d_o - d) and presence, attention,
                                               u_ref, gains -> the same QP on the estimates
===================== ======================== ================================================

The QP is :class:`attclf.clf.barrier_layer.AttCLFCBFQP`: the relaxed CLF row with the network's
attention ``(k1, k2, c1)`` (as ``att_clf_state``/``att_clf_image``) and a hard HOCBF row
(:mod:`attclf.clf.barrier`, Xiao & Belta 2019) per present obstacle slot with the network's
class-K gains (BarrierNet's learned gains, Xiao et al. 2021, next to the paper's stability
attention), positive by construction and the classical
:class:`~attclf.control.cbf_clf_qp.CBFConfig` gains at ``raw = 0``, so an untrained
policy is the CBF-CLF-QP with the network's ``u_ref``. They follow ``HeadConfig.attention``:
``"band"`` (the default), ``p_nom * GAIN_RATIO^tanh(raw)``, within a factor 2 of the classical
gains; ``"floor"``, ``GAIN_FLOOR + softplus(raw + shift)``, unbounded above. Imitation pushes
the gains up (larger gains let the car come closer, as the expert swerves late), and unbounded
they can grow until the barrier acts too late to stay feasible (one small training run with
the earlier road-aligned barrier showed it, docs/obstacles.md; the band's width is a choice,
not tuned on today's barrier). A slot without an obstacle gets a row that can
never bind (an obstacle far behind the car). The image policy's Gaussian obstacle heads are
trained like the ``d, mu, kappa`` heads (NLL, or L2 on the means with ``state_mean="l2"``, on
the dataset's obstacle truths) plus a cross-entropy on presence; their means, with the nominal
size :data:`NOMINAL_SIZE`, feed its barrier rows, a slot counting as present at probability
> 0.5. Frames whose hard rows admit no control are solved relaxed and flagged in
``last_infeasible``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from attclf.clf import AttCLFQPConfig
from attclf.clf.barrier_layer import AttCLFCBFQP
from attclf.control.base import Observation
from attclf.control.cbf_clf_qp import CBFConfig
from attclf.data.schema import OBSTACLE_SLOTS
from attclf.policies.backbone import LSTMState
from attclf.policies.heads import HeadOutputs, MultiHeadMLP, gaussian, gaussian_init
from attclf.policies.inputs import PolicyInputs
from attclf.policies.policies import PolicyConfig, PolicyNet, _ImagePolicy
from attclf.sim.obstacles import obstacle_slots
from attclf.state import OBSERVED, SENSORS, D, S

__all__ = ["BARRIER_CLASSES", "GAIN_FLOOR", "GAIN_RATIO", "NOMINAL_SIZE", "OBSTACLE_SCALING", "SLOTS", "AttCLFCBFImage",
           "AttCLFCBFState", "barrier_qp_control", "observation_slots"]

#: Obstacle slots per frame (those of the obstacle datasets).
SLOTS = OBSTACLE_SLOTS
#: Lower bound of the learned class-K gains of the ``"floor"`` parametrisation [1/s].
GAIN_FLOOR = 0.1
#: The band of the ``"band"`` parametrisation: each gain within this factor of the classical one
#: (unbounded, the learned gains grew until the barrier acted too late, docs/obstacles.md).
GAIN_RATIO = 2.0
_NOMINAL_GAINS = (CBFConfig().p1, CBFConfig().p2)
#: ``(half_length, half_width)`` [m] the image policy assumes for every obstacle it sees (the
#: camera's heads estimate where, not how big): a parked car's, about the middle of the drawn sizes.
NOMINAL_SIZE = (2.4, 1.0)
#: ``(offset, scale)`` [m] of the standardized obstacle position estimates ``s_o - s``, ``d_o - d``
#: (the slot's input scaling of the state policy too).
OBSTACLE_SCALING = {"s": (20.0, 30.0), "d": (0.0, 2.0)}
# An absent slot's barrier: far behind the car, so its row never binds.
_ABSENT_S = -1000.0
# The state policy's view of a slot's distance along the road [m]: beyond it, all the same.
_S_CLIP = 100.0

_OBSERVED_SENSORS = OBSERVED.take(SENSORS)
_OBSERVED_ESTIMATE = OBSERVED.take(("d", "mu", "kappa"))


def _gains(raw: Tensor, nominal: float, how: str = "band") -> Tensor:
    """Raw ``(..., K)`` -> positive gains, ``nominal`` at ``raw = 0``: ``"band"``,
    ``nominal * GAIN_RATIO^tanh(raw)``; ``"floor"``, ``GAIN_FLOOR + softplus(raw + shift)``."""
    if how == "band":
        return nominal * torch.exp(math.log(GAIN_RATIO) * torch.tanh(raw))
    return GAIN_FLOOR + F.softplus(raw + math.log(math.expm1(nominal - GAIN_FLOOR)))


def barrier_qp_control(layer: AttCLFCBFQP, heads: HeadOutputs) -> tuple[Tensor, Tensor, Tensor]:
    """The barrier QP on ``heads``' state (estimates or truths), attention, ``u_ref``, obstacle
    slots and gains: ``u (..., 2)``, the CLF ``slack (...)`` and ``infeasible (...)``."""
    names = ("d_mean", "mu_mean", "kappa_mean", "k1", "k2", "c1", "u_ref", "obstacles", "obstacle_present", "p1", "p2")
    missing = [n for n in names if getattr(heads, n) is None]
    if missing:
        raise ValueError(f"the barrier QP needs head outputs {missing}, which are None")
    d, mu, kappa = heads.d_mean, heads.mu_mean, heads.kappa_mean
    rel, present = heads.obstacles, heads.obstacle_present
    assert d is not None and mu is not None and kappa is not None and rel is not None and present is not None
    x = torch.stack((torch.zeros_like(d), d, mu, heads.v.to(d.dtype), heads.delta.to(d.dtype)), dim=-1)
    rel = rel.to(d.dtype)
    # The car sits at s = 0 of the QP's frame (s does not enter the CLF): an obstacle's s_o is
    # its distance ahead, its d_o the car's d plus the relative offset.
    s_o = torch.where(present, rel[..., 0], _ABSENT_S)
    d_o = d.unsqueeze(-1) + torch.where(present, rel[..., 1], 0.0)
    size = torch.where(present.unsqueeze(-1), rel[..., 2:], 1.0)
    obstacles = torch.cat((torch.stack((s_o, d_o), dim=-1), size), dim=-1)
    attention = torch.stack((heads.k1, heads.k2, heads.c1), dim=-1)  # type: ignore[arg-type]
    gains = torch.stack((heads.p1, heads.p2), dim=-1)  # type: ignore[arg-type]
    return layer.forward_barrier(x, kappa, attention, heads.u_ref, obstacles, gains)  # type: ignore[arg-type]


def observation_slots(obs: Observation, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The obstacle slots of ``n`` observed cars (``obs.state (5,)`` or ``(n, 5)``;
    ``obs.obstacles`` the truths ``(K, 4)`` of one car, a list of them per car, or ``None``):
    ``slots (n, SLOTS, 4)`` relative to each car and ``present (n, SLOTS)``
    (:func:`attclf.sim.obstacles.obstacle_slots`, the datasets' rule)."""
    states = np.asarray(obs.state, dtype=np.float64).reshape(n, -1)
    truths = obs.obstacles
    per_car = [truths] * n if truths is None or (n == 1 and not isinstance(truths, list)) else list(truths)
    if len(per_car) != n:
        raise ValueError(f"obs.obstacles must hold one (K, 4) array per car, got {len(per_car)} for {n} cars")
    slots, present = np.zeros((n, SLOTS, 4)), np.zeros((n, SLOTS), dtype=bool)
    for i, t in enumerate(per_car):
        if t is None:
            continue
        rel = np.array(t, dtype=np.float64).reshape(-1, 4)
        rel[:, 0] -= states[i, S]
        rel[:, 1] -= states[i, D]
        slots[i], present[i] = obstacle_slots(rel, SLOTS)
    return slots, present


class _Barrier(PolicyNet):
    """What both barrier policies share: the barrier QP layer, the gains' decoding, the control."""

    mlp: MultiHeadMLP

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.qp = AttCLFCBFQP(AttCLFQPConfig(clf=config.clf, vehicle=config.vehicle, dtype=config.qp_dtype,
                                             check=config.check))
        #: ``(...)`` bool: the frames of the last :meth:`control` whose hard barrier rows had no solution.
        self.last_infeasible: Tensor | None = None

    def _init_outputs(self, mlp: MultiHeadMLP) -> None:
        super()._init_outputs(mlp)
        for name in ("p1", "p2"):
            mlp.zero_output(name)  # the classical gains at the start

    def _decode_gains(self, raw: Tensor, out: HeadOutputs) -> None:
        names, how = self.mlp.names, self.config.heads.attention
        out.p1 = _gains(raw[names.index("p1"), ..., :SLOTS], _NOMINAL_GAINS[0], how)
        out.p2 = _gains(raw[names.index("p2"), ..., :SLOTS], _NOMINAL_GAINS[1], how)

    def control(self, heads: HeadOutputs) -> Tensor:
        u, _, infeasible = barrier_qp_control(self.qp, heads)  # type: ignore[arg-type]
        self.last_infeasible = infeasible
        return u

    def control_one(self, heads: HeadOutputs) -> tuple[float, float]:
        with torch.no_grad():
            u_a, u_omega = self.control(heads).reshape(2).tolist()
        return u_a, u_omega


class AttCLFCBFState(_Barrier):
    """att-CLF + CBF from the true state: an MLP ``(d, mu, v, delta, kappa)`` and the obstacle
    slots' truths -> ``(k1, k2, c1, u_ref, p1, p2)``, then the barrier QP on the same truths."""

    head_sizes = {"u_a": 1, "u_omega": 1, "k1": 1, "k2": 1, "c1": 1, "p1": SLOTS, "p2": SLOTS}
    _state_offset: Tensor
    _state_scale: Tensor

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        # the state, then per slot (s_o - s, d_o - d, half_length, half_width, present)
        self.mlp = MultiHeadMLP(5 + 5 * SLOTS, self.head_sizes, config.heads.hidden)
        self._init_outputs(self.mlp)
        sc = [getattr(config.heads.scaling, n) for n in OBSERVED.names]
        self.register_buffer("_state_offset", torch.tensor([o for o, _ in sc]), persistent=False)
        self.register_buffer("_state_scale", torch.tensor([c for _, c in sc]), persistent=False)

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, None]:
        s, rel, present = inputs.state, inputs.obstacles, inputs.obstacle_present
        if s is None or rel is None or present is None:
            raise ValueError("policy 'att_clf_cbf_state' needs inputs.state and the obstacle slots "
                             "(inputs.obstacles, inputs.obstacle_present)")
        if rel.shape[-2:] != (SLOTS, 4) or present.shape != rel.shape[:-1] or rel.shape[:-2] != s.shape[:-1]:
            raise ValueError(f"policy 'att_clf_cbf_state' needs obstacles (..., {SLOTS}, 4) and obstacle_present "
                             f"(..., {SLOTS}) over the state's leading shape, got {tuple(rel.shape)}, "
                             f"{tuple(present.shape)}")
        (s_off, s_sc), (d_off, d_sc) = OBSTACLE_SCALING["s"], OBSTACLE_SCALING["d"]
        mask = present.to(s.dtype).unsqueeze(-1)
        slot = torch.stack(((rel[..., 0].clamp(-_S_CLIP, _S_CLIP) - s_off) / s_sc, (rel[..., 1] - d_off) / d_sc,
                            rel[..., 2], rel[..., 3]), dim=-1) * mask
        z = torch.cat(((s - self._state_offset) / self._state_scale,
                       torch.cat((slot, mask), dim=-1).flatten(-2)), dim=-1)
        raw = self.mlp.packed(z)
        cols = s.unbind(-1)
        out = self._decode(raw, *(cols[i] for i in _OBSERVED_SENSORS))
        out.d_mean, out.mu_mean, out.kappa_mean = (cols[i] for i in _OBSERVED_ESTIMATE)
        out.obstacles, out.obstacle_present = rel, present.to(torch.bool)
        self._decode_gains(raw, out)
        return out, None


class AttCLFCBFImage(_Barrier, _ImagePolicy):
    """att-CLF + CBF from images: the att-CLF (image)'s heads plus, per obstacle slot, Gaussian
    estimates of ``s_o - s`` and ``d_o - d``, a presence logit and the gains ``p1, p2``."""

    head_sizes = {"u_a": 1, "u_omega": 1, "v": 1, "delta": 1, "d": 2, "mu": 2, "kappa": 2, "k1": 1, "k2": 1,
                  "c1": 1, "obstacle_s": 2 * SLOTS, "obstacle_d": 2 * SLOTS, "obstacle_p": SLOTS, "p1": SLOTS,
                  "p2": SLOTS}
    ESTIMATE_HEADS = (*_ImagePolicy.ESTIMATE_HEADS, "obstacle_s", "obstacle_d", "obstacle_p")

    def _init_outputs(self, mlp: MultiHeadMLP) -> None:
        super()._init_outputs(mlp)
        for name in ("obstacle_s", "obstacle_d"):
            mlp.set_output_bias(name, gaussian_init(self.config.heads.logvar_range) * SLOTS)
        mlp.zero_output("obstacle_p")

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, LSTMState]:
        if inputs.image is None:
            raise ValueError(f"policy {self.kind!r} needs inputs.image")
        feats, hidden = self.backbone(inputs.image, hidden)
        raw = self.mlp.packed(torch.cat((feats, self._standardized_sensors(inputs.sensors)), dim=-1))
        out = self._decode(raw, *inputs.sensors.unbind(-1))
        names, lead = self.mlp.names, raw.shape[1:-1]
        lv = self.config.heads.logvar_range
        s_mean, out.obstacle_s_logvar = gaussian(raw[names.index("obstacle_s"), ..., :2 * SLOTS].reshape(
            *lead, SLOTS, 2), OBSTACLE_SCALING["s"], lv)
        d_mean, out.obstacle_d_logvar = gaussian(raw[names.index("obstacle_d"), ..., :2 * SLOTS].reshape(
            *lead, SLOTS, 2), OBSTACLE_SCALING["d"], lv)
        out.obstacle_logit = raw[names.index("obstacle_p"), ..., :SLOTS]
        size = torch.tensor(NOMINAL_SIZE, dtype=s_mean.dtype, device=s_mean.device).expand(*s_mean.shape, 2)
        out.obstacles = torch.cat((torch.stack((s_mean, d_mean), dim=-1), size), dim=-1)
        out.obstacle_present = out.obstacle_logit > 0
        self._decode_gains(raw, out)
        return out, hidden


BARRIER_CLASSES: dict[str, type[PolicyNet]] = {"att_clf_cbf_state": AttCLFCBFState,
                                               "att_clf_cbf_image": AttCLFCBFImage}
