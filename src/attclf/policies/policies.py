"""The four learned policies of the paper's Table 1 and our ablation E2E-CLF + learned u_ref
(their :class:`Controller` wrapper is :class:`attclf.policies.controller.LearnedPolicy`).

===================  =======================  ==========================================
kind                 input                    control
===================  =======================  ==========================================
``v_e2e``            image, (v, delta)         CNN+LSTM -> ``u`` directly (tanh-bounded)
``e2e_clf``          image, (v, delta)         estimated d, mu, kappa -> CLF-QP, fixed k1, k2, c1
``e2e_clf_uref``     image, (v, delta)         estimated d, mu, kappa + u_ref -> CLF-QP, fixed k1, k2, c1
``att_clf_image``    image, (v, delta)         estimated d, mu, kappa + attention + u_ref -> att-CLF QP
``att_clf_state``    true (d, mu, v, delta,    MLP -> attention + u_ref -> att-CLF QP
                     kappa)
===================  =======================  ==========================================

State-source decision (used identically in training and evaluation): the QP of every image
policy uses the network's own estimates of ``d, mu, kappa`` (Gaussian means) and the car's
own sensors for ``v, delta`` (wheel encoders and the steering feedback of a real car, the
true values of the dataset / ``obs.state`` here). The ``v, delta`` heads only carry the
auxiliary L2 loss of Sec. 5.2. The image policies never see the true ``d, mu, kappa`` or the
road; :func:`policy_inputs` is the single place that decides what each policy sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple, get_args

import numpy as np
import torch
from torch import Tensor, nn

from attclf.clf import AttCLFQP, AttCLFQPConfig, CLFQPConfig
from attclf.control.clf_qp import speed_reference
from attclf.dynamics import VehicleParams
from attclf.methods import IMAGE_KINDS, OBSTACLE_KINDS
from attclf.policies.backbone import CNNLSTM, BackboneConfig, ConvEncoder, LSTMState
from attclf.policies.heads import (
    HeadConfig,
    HeadOutputs,
    MultiHeadMLP,
    affine,
    band,
    bounded,
    floored,
    gaussian,
    gaussian_init,
)
from attclf.policies.heads_qp import qp_control, qp_control_one
from attclf.policies.inputs import PolicyInputs as PolicyInputs
from attclf.policies.inputs import policy_inputs as policy_inputs
from attclf.state import ATTENTION, ESTIMATE, OBSERVED, SENSORS

PolicyKind = Literal["v_e2e", "e2e_clf", "e2e_clf_uref", "att_clf_image", "att_clf_state", "att_clf_cbf_state",
                     "att_clf_cbf_image"]
#: Every kind a PolicyConfig (and a checkpoint) may hold.
LEARNED_KINDS: tuple[str, ...] = get_args(PolicyKind)
#: The lane-keeping kinds of the paper's comparison (the obstacle extension's are
#: :data:`attclf.methods.OBSTACLE_KINDS`, built in :mod:`attclf.policies.barrier`).
POLICY_KINDS: tuple[str, ...] = tuple(k for k in LEARNED_KINDS if k not in OBSTACLE_KINDS)

# What the state policy reads of an observed state (attclf.state).
_OBSERVED_SENSORS = OBSERVED.take(SENSORS)
_OBSERVED_ESTIMATE = OBSERVED.take(ESTIMATE)


@dataclass(frozen=True)
class PolicyConfig:
    """One learned policy.

    Attributes:
        kind: which policy: v_e2e, e2e_clf, e2e_clf_uref, att_clf_image, att_clf_state, or one
            of the obstacle extension's att_clf_cbf_state, att_clf_cbf_image (:mod:`attclf.policies.barrier`).
        backbone: the CNN+LSTM (image policies).
        heads: the MLP heads and output maps.
        clf: QP settings: eps, H_a, H_omega and slack_weight for every QP policy; k1, k2, c1,
            v_target and k_v are E2E-CLF's fixed CLF (k1, k2, c1 also that of E2E-CLF + learned
            u_ref), and k1, k2, c1 the nominal attention of
            the att-CLFs (the centre of the band of ``heads.attention_ratio``).
        vehicle: actuator bounds (the box of V-E2E's output and of every QP) and geometry.
        qp_dtype: precision of the CLF terms and the QP.
        check: validate attention and the curvilinear singularity at every QP (a clear
            error instead of a wrong control; costs a few microseconds).
    """

    kind: PolicyKind = "att_clf_image"
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)
    clf: CLFQPConfig = field(default_factory=CLFQPConfig)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    qp_dtype: Literal["float32", "float64"] = "float64"
    check: bool = True

    def __post_init__(self) -> None:
        if self.kind not in LEARNED_KINDS:
            raise ValueError(f"PolicyConfig.kind must be one of {LEARNED_KINDS}, got {self.kind!r}")
        if self.qp_dtype not in ("float32", "float64"):
            raise ValueError(f"PolicyConfig.qp_dtype must be float32 or float64, got {self.qp_dtype!r}")

    @property
    def uses_image(self) -> bool:
        return self.kind in IMAGE_KINDS


class PolicyOutput(NamedTuple):
    """``u (B, T, 2)`` [m/s^2, rad/s], the head outputs, the new LSTM state (or ``None``)."""

    u: Tensor
    heads: HeadOutputs
    hidden: LSTMState | None


class PolicyNet(nn.Module):
    """Base of the learned policies: ``forward(inputs, hidden) -> PolicyOutput``.

    Subclasses define :meth:`heads` (network -> :class:`HeadOutputs`) and :meth:`control`
    (head outputs -> ``u``); splitting the two lets uncertainty propagation sample
    the Gaussian heads and re-run only the QP.
    """

    head_sizes: dict[str, int] = {}
    # buffers (registered in __init__ and _init_decoder)
    u_max: Tensor
    _u_bound: Tensor
    _aux_offset: Tensor
    _aux_scale: Tensor
    _mean_offset: Tensor
    _mean_scale: Tensor
    _sensor_offset: Tensor
    _sensor_scale: Tensor
    _attention_nominal: Tensor

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        params = config.vehicle
        self.register_buffer("u_max", torch.tensor([params.u_a_max, params.u_omega_max]), persistent=False)
        self.qp = AttCLFQP(AttCLFQPConfig(clf=config.clf, vehicle=params, dtype=config.qp_dtype, check=config.check))
        self._init_decoder()

    @property
    def kind(self) -> str:
        return self.config.kind

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, LSTMState | None]:
        raise NotImplementedError

    def control(self, heads: HeadOutputs) -> Tensor:
        """``u (..., 2)`` from the head outputs (through the QP for the CLF policies)."""
        return qp_control(self.qp, heads)[0]

    def control_one(self, heads: HeadOutputs) -> tuple[float, float]:
        """:meth:`control` of one frame (heads of one element), on floats, without gradients:
        ``(u_a, u_omega)`` through the QP layer's float path (:meth:`AttCLFQP.solve_one`),
        rounded to the heads' dtype as :meth:`control` returns it."""
        u_a, u_omega, _ = qp_control_one(self.qp, heads)
        if heads.v.dtype == torch.float32:
            return float(np.float32(u_a)), float(np.float32(u_omega))
        return u_a, u_omega

    def forward(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> PolicyOutput:
        heads, hidden = self.heads(inputs, hidden)
        return PolicyOutput(self.control(heads), heads, hidden)

    def _init_outputs(self, mlp: MultiHeadMLP) -> None:
        cfg = self.config
        # Attention starts exactly at the nominal gains of the classical CLF-QP (raw = 0 in
        # the band), so an untrained att-CLF is that controller with the network's u_ref.
        for name in ATTENTION.names:
            if name in mlp.names:
                mlp.zero_output(name)
        for name in ("d", "mu", "kappa"):
            if name in mlp.names:
                mlp.set_output_bias(name, gaussian_init(cfg.heads.logvar_range))

    # Head groups decoded together, in the order the heads are stacked in ``head_sizes``
    # (each policy's heads of one group are consecutive, so a group is a slice of the
    # packed MLP output and its decoding is one or two tensor ops, not one or two per head).
    _GROUPS = (("control", ("u_a", "u_omega")), ("aux", ("v", "delta")), ("gauss", ("d", "mu", "kappa")),
               ("attention", ("k1", "k2", "c1")))

    def _init_decoder(self) -> None:
        cfg = self.config.heads
        sc = cfg.scaling
        names = tuple(self.head_sizes)
        self._slices: dict[str, slice] = {}
        for group, members in self._GROUPS:
            if members[0] not in names:
                continue
            a = names.index(members[0])
            if names[a:a + len(members)] != members:
                raise AssertionError(f"{type(self).__name__}.head_sizes must list {members} consecutively")
            self._slices[group] = slice(a, a + len(members))
        col = lambda values: torch.tensor(values, dtype=torch.float32).view(-1, 1, 1)  # noqa: E731  (k, B, T)
        self.register_buffer("_u_bound", self.u_max.view(2, 1, 1).clone(), persistent=False)
        self.register_buffer("_aux_offset", col([sc.v[0], sc.delta[0]]), persistent=False)
        self.register_buffer("_aux_scale", col([sc.v[1], sc.delta[1]]), persistent=False)
        gs = [getattr(sc, n) for n in ("d", "mu", "kappa")]
        self.register_buffer("_mean_offset", col([g[0] for g in gs]), persistent=False)
        self.register_buffer("_mean_scale", col([g[1] for g in gs]), persistent=False)
        self.register_buffer("_sensor_offset", torch.tensor([sc.v[0], sc.delta[0]]), persistent=False)
        self.register_buffer("_sensor_scale", torch.tensor([sc.v[1], sc.delta[1]]), persistent=False)
        c = self.config.clf
        self.register_buffer("_attention_nominal", col([c.k1, c.k2, c.c1]), persistent=False)

    def _decode(self, raw: Tensor, v: Tensor, delta: Tensor) -> HeadOutputs:
        """Packed raw head outputs ``(n_heads, B, T, size)`` (:meth:`MultiHeadMLP.packed`) and
        the sensors ``v, delta (B, T)`` -> :class:`HeadOutputs` in physical units, each group
        through its map of :mod:`attclf.policies.heads` with the group's scales stacked along
        the head axis."""
        cfg = self.config.heads
        out = HeadOutputs(v=v, delta=delta)
        sl = self._slices
        if "control" in sl:
            u = bounded(raw[sl["control"], ..., 0], self._u_bound).movedim(0, -1)
            if self.kind == "v_e2e":
                out.u_direct = u
            else:
                out.u_ref = u
        if "aux" in sl:
            out.v_hat, out.delta_hat = affine(raw[sl["aux"]], (self._aux_offset, self._aux_scale)).unbind(0)
        if "gauss" in sl:
            mean, logvar = gaussian(raw[sl["gauss"]], (self._mean_offset, self._mean_scale), cfg.logvar_range)
            out.d_mean, out.mu_mean, out.kappa_mean = mean.unbind(0)
            out.d_logvar, out.mu_logvar, out.kappa_logvar = logvar.unbind(0)
        if "attention" in sl:
            raw_att = raw[sl["attention"]]
            att = (band(raw_att, self._attention_nominal, cfg.attention_ratio) if cfg.attention == "band"
                   else floored(raw_att, cfg.attention_floor))
            out.k1, out.k2, out.c1 = att.unbind(0)
        return out

    def _standardized_sensors(self, sensors: Tensor) -> Tensor:
        return (sensors - self._sensor_offset) / self._sensor_scale


class _ImagePolicy(PolicyNet):
    """CNN+LSTM features plus the car's own sensors ``(v, delta)`` into the heads.

    The expert's control is a steering *rate*: which rate is right depends on the current
    steering angle, which no camera frame shows. Without the sensors V-E2E and the reference
    control can only learn the mean label (they did: constant outputs, half the CNN features
    dead); the QP policies see ``(v, delta)`` through the CLF anyway. The heads that estimate
    the state see them only with ``HeadConfig.sensors_to_estimates``.
    """

    # Heads that estimate the state from the camera (not the control or attention heads).
    ESTIMATE_HEADS: tuple[str, ...] = ("v", "delta", "d", "mu", "kappa")

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.backbone = CNNLSTM(config.backbone)
        n = self.backbone.out_dim
        # The sensors are the last two inputs of the heads; see HeadConfig.sensors_to_estimates.
        blind = {} if config.heads.sensors_to_estimates else {
            h: (n, n + 1) for h in self.ESTIMATE_HEADS if h in self.head_sizes}
        self.mlp = MultiHeadMLP(n + 2, self.head_sizes, config.heads.hidden, hidden_inputs=blind)
        self._init_outputs(self.mlp)

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, LSTMState]:
        if inputs.image is None:
            raise ValueError(f"policy {self.kind!r} needs inputs.image")
        feats, hidden = self.backbone(inputs.image, hidden)
        x = torch.cat((feats, self._standardized_sensors(inputs.sensors)), dim=-1)
        return self._decode(self.mlp.packed(x), *inputs.sensors.unbind(-1)), hidden


class VE2E(_ImagePolicy):
    """V-E2E (Amini et al. 2021): CNN+LSTM straight to ``u``, bounded to the actuator box."""

    head_sizes = {"u_a": 1, "u_omega": 1}

    def control(self, heads: HeadOutputs) -> Tensor:
        if heads.u_direct is None:
            raise ValueError("V-E2E's control needs head output u_direct, which is None")
        return heads.u_direct

    def control_one(self, heads: HeadOutputs) -> tuple[float, float]:
        if heads.u_direct is None:
            raise ValueError("V-E2E's control needs the head output u_direct, which is None")
        u_a, u_omega = heads.u_direct.reshape(2).tolist()
        return u_a, u_omega


class E2ECLF(_ImagePolicy):
    """E2E-CLF: CNN+LSTM estimates d, mu, kappa; the CLF-QP with the fixed ``clf`` parameters
    and the speed-holding reference of the classical CLF-QP (no learned attention or u_ref)."""

    head_sizes = {"v": 1, "delta": 1, "d": 2, "mu": 2, "kappa": 2}

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, LSTMState]:
        out, hidden = super().heads(inputs, hidden)
        c = self.config.clf
        _fix_gains(out, c)
        out.u_ref = speed_reference(out.v, c.v_target, c.k_v, self.config.vehicle)
        return out, hidden


class E2ECLFURef(_ImagePolicy):
    """E2E-CLF + learned u_ref, the ablation between E2E-CLF and att-CLF (image): the heads of
    att-CLF (image) without the attention, so the CLF-QP has E2E-CLF's fixed ``clf`` k1, k2, c1
    and a learned reference control."""

    head_sizes = {"u_a": 1, "u_omega": 1, "v": 1, "delta": 1, "d": 2, "mu": 2, "kappa": 2}

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, LSTMState]:
        out, hidden = super().heads(inputs, hidden)
        _fix_gains(out, self.config.clf)
        return out, hidden


def _fix_gains(out: HeadOutputs, clf: CLFQPConfig) -> None:
    """Set ``out``'s attention to the fixed CLF gains ``clf.k1, clf.k2, clf.c1`` (shape of ``d_mean``)."""
    if out.d_mean is None:
        raise ValueError("fixed CLF gains take the shape of head output d_mean, which is None")
    d_mean = out.d_mean
    out.k1, out.k2, out.c1 = (torch.full_like(d_mean, value) for value in (clf.k1, clf.k2, clf.c1))


class AttCLFImage(_ImagePolicy):
    """att-CLF from images: CNN+LSTM estimates d, mu, kappa, the attention k1, k2, c1 and
    u_ref; the att-CLF QP gives ``u``."""

    head_sizes = {"u_a": 1, "u_omega": 1, "v": 1, "delta": 1, "d": 2, "mu": 2, "kappa": 2,
                  "k1": 1, "k2": 1, "c1": 1}


class AttCLFState(PolicyNet):
    """att-CLF from the true state: an MLP ``(d, mu, v, delta, kappa) -> (k1, k2, c1, u_ref)``
    (no LSTM: the state is Markov), then the att-CLF QP on the same true state."""

    head_sizes = {"u_a": 1, "u_omega": 1, "k1": 1, "k2": 1, "c1": 1}
    _state_offset: Tensor
    _state_scale: Tensor

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.mlp = MultiHeadMLP(5, self.head_sizes, config.heads.hidden)
        self._init_outputs(self.mlp)
        sc = [getattr(config.heads.scaling, n) for n in OBSERVED.names]
        self.register_buffer("_state_offset", torch.tensor([o for o, _ in sc]), persistent=False)
        self.register_buffer("_state_scale", torch.tensor([c for _, c in sc]), persistent=False)

    def heads(self, inputs: PolicyInputs, hidden: LSTMState | None = None) -> tuple[HeadOutputs, None]:
        if inputs.state is None:
            raise ValueError("policy 'att_clf_state' needs inputs.state = (d, mu, v, delta, kappa)")
        s = inputs.state
        z = (s - self._state_offset) / self._state_scale
        cols = s.unbind(-1)  # one view per column: cheaper than gathering columns by index lists
        out = self._decode(self.mlp.packed(z), *(cols[i] for i in _OBSERVED_SENSORS))
        out.d_mean, out.mu_mean, out.kappa_mean = (cols[i] for i in _OBSERVED_ESTIMATE)
        return out, None


def image_encoder(net: PolicyNet) -> ConvEncoder:
    """The CNN of an image policy; ``ValueError`` for a policy without a camera."""
    backbone = getattr(net, "backbone", None)
    if not isinstance(backbone, CNNLSTM):
        raise ValueError(f"policy {net.kind!r} has no image encoder")
    return backbone.encoder


_CLASSES: dict[str, type[PolicyNet]] = {"v_e2e": VE2E, "e2e_clf": E2ECLF, "e2e_clf_uref": E2ECLFURef,
                                        "att_clf_image": AttCLFImage, "att_clf_state": AttCLFState}


def build_policy(config: PolicyConfig) -> PolicyNet:
    """The network for ``config.kind`` (parameters drawn from torch's global RNG)."""
    if config.kind not in _CLASSES:  # the barrier policies build on the classes here
        from attclf.policies.barrier import BARRIER_CLASSES

        return BARRIER_CLASSES[config.kind](config)
    return _CLASSES[config.kind](config)
