"""Independent MLP heads and the maps from their raw outputs to physical quantities.

Sec. 5.2: "independent MLP heads of hidden size (32, 32) for different outputs u_a, u_omega
and intermediate estimates v, delta, d, mu, kappa, k1, k2, c1". :class:`MultiHeadMLP` keeps
the heads independent (no weight is shared between two heads) but evaluates all of them with
one batched matmul per layer: ten separate ``nn.Sequential`` would cost ~30 tiny kernel calls a
step, which at batch 1 on a CPU is most of the time budget.

Every head predicts in *standardized* units (``(q - offset) / scale`` from
:class:`StateScaling`), so one learning rate suits d [m], mu [rad] and kappa [1/m] alike; the
decoders below turn raw outputs into physical units.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class StateScaling:
    """``(offset, scale)`` per state quantity: heads predict ``(q - offset) / scale``.

    Attributes:
        d: lateral offset [m].
        mu: heading error [rad].
        v: speed [m/s].
        delta: steering angle [rad].
        kappa: road curvature [1/m].
    """

    d: tuple[float, float] = (0.0, 1.0)
    mu: tuple[float, float] = (0.0, 0.2)
    v: tuple[float, float] = (8.0, 2.0)
    delta: tuple[float, float] = (0.0, 0.2)
    kappa: tuple[float, float] = (0.0, 0.05)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            offset, scale = getattr(self, f.name)
            if not (math.isfinite(offset) and math.isfinite(scale) and scale > 0):
                raise ValueError(f"StateScaling.{f.name} needs a finite offset and a positive scale, "
                                 f"got {getattr(self, f.name)!r}")


@dataclass(frozen=True)
class HeadConfig:
    """Output heads.

    Attributes:
        hidden: hidden sizes of every head's MLP (the paper: 32, 32).
        attention: how raw attention outputs become k1, k2 [s] and c1: ``"band"``, each
            ``k_nom * r^tanh(raw)`` within ``[k_nom / r, k_nom * r]`` around the nominal gains of
            the policy's CLF (:func:`band`), so the att-CLF of Sec. 4.1 stays a CLF whose QP
            stabilises for any network output; ``"floor"``, ``attention_floor + softplus(raw)``
            (:func:`floored`), the parametrisation of format-1 checkpoints, kept to load them.
            The barrier policies' class-K gains follow the same choice
            (:mod:`attclf.policies.barrier`).
        attention_ratio: ratio ``r > 1`` of the band.
        attention_floor: lower bound of the ``"floor"`` parametrisation.
        logvar_range: bounds of the standardized log-variance of the Gaussian heads; keeps
            ``exp(-logvar)`` in the negative log-likelihood finite early in training.
        scaling: standardization of the state quantities.
        sensors_to_estimates: whether the car's sensors ``(v, delta)`` also feed the heads
            that *estimate* the state from the image (d, mu, kappa and the auxiliary v, delta).
            With them, a small demo-scale training reads d off the steering angle (delta
            correlates with d through the expert's feedback) and the vision branch dies
            (docs/policies.md, "Known problem"); False keeps them out of those heads, so the
            estimates can only come from the camera. The control, u_ref and attention heads
            see the sensors either way (a steering *rate* needs the current angle).
    """

    hidden: tuple[int, ...] = (32, 32)
    attention: Literal["band", "floor"] = "band"
    attention_ratio: float = 3.0
    attention_floor: float = 0.05
    logvar_range: tuple[float, float] = (-12.0, 4.0)
    scaling: StateScaling = dataclasses.field(default_factory=StateScaling)
    sensors_to_estimates: bool = True

    def __post_init__(self) -> None:
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"HeadConfig.hidden must be positive sizes, got {self.hidden}")
        if self.attention not in ("band", "floor"):
            raise ValueError(f"HeadConfig.attention must be 'band' or 'floor', got {self.attention!r}")
        if not (math.isfinite(self.attention_ratio) and self.attention_ratio > 1):
            raise ValueError(f"HeadConfig.attention_ratio must be finite and > 1, got {self.attention_ratio}")
        if not (math.isfinite(self.attention_floor) and self.attention_floor > 0):
            raise ValueError(f"HeadConfig.attention_floor must be positive, got {self.attention_floor}")
        lo, hi = self.logvar_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"HeadConfig.logvar_range must be finite and ordered, got {self.logvar_range}")


class MultiHeadMLP(nn.Module):
    """Independent MLPs ``in_dim -> hidden... -> size_k``, one per named head.

    ``forward(x (..., in_dim)) -> {name: (..., size_k)}``. Head ``k``'s weights are slice ``k``
    of stacked tensors; the first layer of all heads is one ``Linear(in_dim, H*hidden[0])``
    (block ``k`` of its output feeds only head ``k``).

    ``hidden_inputs`` maps a head name to input columns that head must not see: their
    first-layer weights are multiplied by a fixed 0/1 mask in every forward pass (so they
    stay out of the head whatever the optimizer or a loaded state dict does).
    """

    def __init__(self, in_dim: int, heads: Mapping[str, int], hidden: tuple[int, ...] = (32, 32),
                 hidden_inputs: Mapping[str, Sequence[int]] | None = None) -> None:
        super().__init__()
        if not heads or any(s < 1 for s in heads.values()):
            raise ValueError(f"MultiHeadMLP needs at least one head of positive size, got {dict(heads)}")
        self.names = tuple(heads)
        self.sizes = tuple(int(s) for s in heads.values())
        n, out = len(self.names), max(self.sizes)
        self.hidden = tuple(hidden)
        self.first = nn.Linear(in_dim, n * hidden[0])
        dims = list(hidden) + [out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in itertools.pairwise(dims):
            bound = 1 / math.sqrt(d_in)  # nn.Linear's default init, per head
            self.weights.append(nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound)))
        self.register_buffer("input_mask", None, persistent=False)  # (n*h0, in_dim) or None
        if hidden_inputs:
            unknown = set(hidden_inputs) - set(self.names)
            if unknown:
                raise ValueError(f"MultiHeadMLP hidden_inputs names unknown heads {sorted(unknown)}")
            mask = torch.ones(n, hidden[0], in_dim)
            for name, cols in hidden_inputs.items():
                mask[self.names.index(name), :, list(cols)] = 0.0
            with torch.no_grad():
                self.first.weight.mul_(mask.view(n * hidden[0], in_dim))
            self.input_mask = mask.view(n * hidden[0], in_dim)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        h = self.packed(x)
        return {name: h[k, ..., :size] for k, (name, size) in enumerate(zip(self.names, self.sizes))}

    def packed(self, x: Tensor) -> Tensor:
        """All heads' raw outputs as one tensor ``(n_heads, ..., max size)``: head ``k`` is
        ``[k, ..., :size_k]`` (the columns past its size are unused). Slicing this instead of
        building the dict saves ~2 tensor ops per head at a control step."""
        h, W, b = self._hidden(x)
        return torch.baddbmm(b, h, W).view(len(self.names), *x.shape[:-1], W.shape[-1])

    def last_hidden(self, x: Tensor) -> Tensor:
        """Every head's last hidden layer ``(n_heads, ..., hidden[-1])`` from ``x (..., in_dim)``."""
        h, _, _ = self._hidden(x)
        return h.view(len(self.names), *x.shape[:-1], h.shape[-1])

    def output(self, hidden: Tensor) -> Tensor:
        """The raw outputs ``(n_heads, ..., max size)`` from :meth:`last_hidden`'s ``hidden``."""
        n, lead = hidden.shape[0], hidden.shape[1:-1]
        W, b = cast(Tensor, self.weights[-1]), cast(Tensor, self.biases[-1])
        return torch.baddbmm(b, hidden.reshape(n, -1, hidden.shape[-1]), W).view(n, *lead, W.shape[-1])

    def _hidden(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(h (n_heads, N, hidden[-1]), W, b)``: the last hidden layer of the flattened ``x``
        and the last layer's weights and biases."""
        n = len(self.names)
        W = self.first.weight if self.input_mask is None else self.first.weight * self.input_mask
        h = F.linear(x.reshape(-1, x.shape[-1]), W, self.first.bias).relu_()  # (N, n*h0)
        h = h.view(-1, n, self.hidden[0]).transpose(0, 1)                                     # (n, N, h0)
        # ParameterList's own iteration looks every entry up by name (~4 us each).
        # (every entry is a Parameter: the lists are filled in __init__, never with None)
        weights = cast("Iterable[Tensor]", self.weights._parameters.values())
        biases = cast("Iterable[Tensor]", self.biases._parameters.values())
        layers = zip(weights, biases)
        W, b = next(layers)
        for W_next, b_next in layers:  # every layer but the last, then (W, b) is the last
            h = torch.baddbmm(b, h, W).relu_()
            W, b = W_next, b_next
        return h, W, b

    @torch.no_grad()
    def zero_output(self, name: str) -> None:
        """Start head ``name`` at raw output exactly 0 for any input (last-layer weights and
        bias zero; its gradient reaches the last layer from the first step)."""
        k = self.names.index(name)
        self.biases[-1][k].zero_()
        self.weights[-1][k].zero_()

    @torch.no_grad()
    def set_output_bias(self, name: str, values: Tensor | list[float]) -> None:
        """Start head ``name`` at the raw output ``values`` (its last-layer weights shrunk so
        the output is close to ``values`` for any input)."""
        k = self.names.index(name)
        v = torch.as_tensor(values, dtype=self.biases[-1].dtype)
        self.biases[-1][k, 0, : self.sizes[k]] = v
        self.weights[-1][k].mul_(0.1)


# ----------------------------------------------------------------------------- decoders


def bounded(raw: Tensor, bound: Tensor | float) -> Tensor:
    """``bound * tanh(raw)``: a control inside the actuator box by construction."""
    return bound * torch.tanh(raw)


def gaussian(raw: Tensor, scale: tuple[float, float] | tuple[Tensor, Tensor],
             logvar_range: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """Raw ``(..., 2)`` -> ``(mean, logvar)`` ``(...)`` in physical units (Kendall & Gal 2017).

    The standardized log-variance is squashed into ``logvar_range`` with a sigmoid; the
    physical one adds ``2 log scale``. ``scale = (offset, s)`` as floats, or as tensors that
    broadcast against ``raw[..., 0]`` (several heads decoded at once).
    """
    offset, s = scale
    lo, hi = logvar_range
    mean = offset + s * raw[..., 0]
    log_s = math.log(s) if isinstance(s, float) else torch.log(s)
    logvar = lo + (hi - lo) * torch.sigmoid(raw[..., 1]) + 2 * log_s
    return mean, logvar


def gaussian_init(logvar_range: tuple[float, float], logvar0: float = 0.0) -> list[float]:
    """Raw output that decodes to mean = offset and standardized logvar ``logvar0``."""
    lo, hi = logvar_range
    frac = min(max((logvar0 - lo) / (hi - lo), 1e-3), 1 - 1e-3)
    return [0.0, math.log(frac / (1 - frac))]


def affine(raw: Tensor, scale: tuple[float, float] | tuple[Tensor, Tensor]) -> Tensor:
    """Raw ``(..., 1)`` -> ``offset + scale * raw`` ``(...)`` (floats, or broadcasting tensors)."""
    return scale[0] + scale[1] * raw[..., 0]


def band(raw: Tensor, nominal: Tensor | float, ratio: float) -> Tensor:
    """Raw ``(..., 1)`` -> ``nominal * exp(ln(ratio) * tanh(raw))`` ``(...)``.

    The value stays in ``[nominal / ratio, nominal * ratio]`` (open at both ends), equals
    ``nominal`` at ``raw = 0`` and moves by the same factor up as down; its derivative
    ``value * ln(ratio) * (1 - tanh(raw)^2)`` is positive for every finite ``raw``.
    ``nominal`` broadcasts against ``raw[..., 0]``.
    """
    return nominal * torch.exp(math.log(ratio) * torch.tanh(raw[..., 0]))


def floored(raw: Tensor, floor: float) -> Tensor:
    """Raw ``(..., 1)`` -> ``floor + softplus(raw)`` ``(...)``: positive, unbounded above."""
    return floor + F.softplus(raw[..., 0])


# ------------------------------------------------------------------------- head outputs


@dataclass
class HeadOutputs:
    """What a policy network says at each frame, before any QP.

    All tensors share leading dimensions ``(...)``: ``(B, T)`` from a training window, ``(1, 1)``
    from a control step. Fields a policy does not have are ``None``.

    Attributes:
        v: speed the QP uses [m/s]; the car's own sensor (never an estimate).
        delta: steering angle the QP uses [rad]; the car's own sensor.
        d_mean: lateral offset [m] the QP uses: the Gaussian mean (image policies) or the true
            value (state policy).
        d_logvar: log-variance of the ``d`` estimate [log m^2]; image policies with state heads.
        mu_mean: heading error [rad], as ``d_mean``.
        mu_logvar: log-variance of ``mu`` [log rad^2].
        kappa_mean: road curvature [1/m], as ``d_mean``.
        kappa_logvar: log-variance of ``kappa`` [log m^-2].
        v_hat: the network's auxiliary speed estimate [m/s] (trained, not used by the QP).
        delta_hat: the auxiliary steering estimate [rad].
        k1: attention gain on d' [s], positive.
        k2: attention gain on mu' [s], positive.
        c1: attention weight on the heading term, positive.
        u_ref: reference control ``(..., 2)`` [m/s^2, rad/s] of the QP cost.
        u_direct: the control of a policy without QP (V-E2E) ``(..., 2)``.
        obstacles: the barrier policies' obstacle slots ``(..., K, 4)`` = ``(s_o - s, d_o - d,
            half_length, half_width)`` [m] the barrier rows use: the truths (state policy) or
            the Gaussian means with a nominal size (image policy).
        obstacle_present: ``(..., K)`` bool, which slots hold an obstacle (absent ones get no row).
        obstacle_s_logvar: ``(..., K)``, log-variance of the estimate of ``s_o - s`` [log m^2].
        obstacle_d_logvar: ``(..., K)``, log-variance of the estimate of ``d_o - d`` [log m^2].
        obstacle_logit: ``(..., K)``, the logit of the estimated presence.
        p1: ``(..., K)`` class-K gain of each obstacle's HOCBF [1/s], positive.
        p2: ``(..., K)`` the second class-K gain [1/s], positive.
    """

    v: Tensor
    delta: Tensor
    d_mean: Tensor | None = None
    d_logvar: Tensor | None = None
    mu_mean: Tensor | None = None
    mu_logvar: Tensor | None = None
    kappa_mean: Tensor | None = None
    kappa_logvar: Tensor | None = None
    v_hat: Tensor | None = None
    delta_hat: Tensor | None = None
    k1: Tensor | None = None
    k2: Tensor | None = None
    c1: Tensor | None = None
    u_ref: Tensor | None = None
    u_direct: Tensor | None = None
    obstacles: Tensor | None = None
    obstacle_present: Tensor | None = None
    obstacle_s_logvar: Tensor | None = None
    obstacle_d_logvar: Tensor | None = None
    obstacle_logit: Tensor | None = None
    p1: Tensor | None = None
    p2: Tensor | None = None

    # Trailing (per-frame) axes of the fields that have them; the others are ``(...)``.
    _TRAILING: ClassVar[dict[str, int]] = {"u_ref": 1, "u_direct": 1, "obstacles": 2, "obstacle_present": 1, "obstacle_s_logvar": 1,
                 "obstacle_d_logvar": 1, "obstacle_logit": 1, "p1": 1, "p2": 1}

    def map(self, fn: Callable[[Tensor], Tensor]) -> HeadOutputs:
        """Apply ``fn`` to every present tensor, to the leading dimensions only (a field with
        per-frame axes, e.g. ``u_ref (..., 2)``, is seen one component at a time)."""
        out: dict[str, Any] = {}  # field name -> value of that field's type
        for f in dataclasses.fields(self):
            t = getattr(self, f.name)
            k = self._TRAILING.get(f.name, 0)
            if t is None:
                out[f.name] = None
            elif k:
                tail = t.shape[t.ndim - k:]
                cols = t.reshape(*t.shape[:t.ndim - k], -1)
                mapped = torch.stack([fn(cols[..., i]) for i in range(cols.shape[-1])], dim=-1)
                out[f.name] = mapped.reshape(*mapped.shape[:-1], *tail)
            else:
                out[f.name] = fn(t)
        return HeadOutputs(**out)

    def flatten(self) -> HeadOutputs:
        """Leading dimensions merged into one ``(N,)``."""
        return self.map(lambda t: t.reshape(-1))

    @property
    def lead_shape(self) -> torch.Size:
        return self.v.shape
