"""Propagation of a Gaussian state estimate to one control: sample, batched QPs, KDE, argmax.

:func:`propagate` checks the inputs, samples the states, solves the ``B*N`` att-CLF QPs as one
batch (an :class:`attclf.clf.AttCLFQP` layer, or :func:`attclf.clf.clf_qp_problem` directly for
per-batch constants) and picks the most likely control. :class:`UncertaintyPropagation` is the
policies' stateful wrapper: a seeded generator, the QP constants, and head outputs as input.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from attclf.clf import AttCLFQP, AttCLFQPConfig, CLFQPConfig, clf_qp_problem, lane_keeping_clf
from attclf.dynamics import VehicleParams
from attclf.qp import solve_qp
from attclf.state import CONTROL_DIM
from attclf.uncertainty.config import SD, SKAPPA, SMU, Prior, PropagationResult, UncertaintyConfig
from attclf.uncertainty.probes import _attach_grad, _np_most_likely_control, _wrap
from attclf.uncertainty.sampling import _check_finite, _check_mean, _np, _sample_noise

_DEFAULT_QP = CLFQPConfig()


def _per_batch(name: str, value: Any, B: int, dtype: np.dtype) -> np.ndarray:
    if isinstance(value, (float, int)):
        return np.full(B, value, dtype)
    t = _np(value, dtype)
    if t.ndim == 2 and t.shape[-1] == 1:
        t = t[:, 0]
    if t.ndim == 0:
        t = np.full(B, t)
    if t.shape != (B,):
        raise ValueError(f"{name} must be a scalar, (B,) or (B, 1) with B = {B}, got shape {tuple(t.shape)}")
    return t


def _is_scalar(x: Any) -> bool:
    return not isinstance(x, (Tensor, np.ndarray)) or x.ndim == 0


_NP_DTYPE: dict[torch.dtype, np.dtype] = {torch.float64: np.dtype(np.float64), torch.float32: np.dtype(np.float32),
                                           torch.float16: np.dtype(np.float16)}
#: a tensor or a NumPy array (the computation runs in its floating dtype)
Array = Tensor | np.ndarray


def propagate(mean: Array, log_var: Array, v: Array | float, delta: Array | float,
              k1: Array | float, k2: Array | float, c1: Array | float, u_ref: Array,
              cfg: UncertaintyConfig = UncertaintyConfig(), generator: torch.Generator | None = None, *,
              prior: Prior | None = None, eps: Tensor | float = _DEFAULT_QP.eps,
              H: tuple[float, float] | Tensor = (_DEFAULT_QP.H_a, _DEFAULT_QP.H_omega),
              slack_weight: float | Tensor = _DEFAULT_QP.slack_weight,
              params: VehicleParams = VehicleParams(),
              solver: Callable[[Tensor], Tensor] | None = None) -> PropagationResult:
    """Propagate a Gaussian state estimate through the att-CLF QP to the most likely control.

    Args:
        mean: ``(3,)`` or ``(B, 3)`` means of ``(d [m], mu [rad], kappa [1/m])`` (a tensor or
            a NumPy array; the computation runs in its floating dtype).
        log_var: same shape, their log-variances.
        v: speed [m/s], scalar or ``(B,)`` (from the car's sensors: not sampled).
        delta: steering angle [rad], scalar or ``(B,)`` (sensors: not sampled).
        k1, k2: attention gains [s], scalar or ``(B,)``, positive.
        c1: attention weight, scalar or ``(B,)``, positive.
        u_ref: reference control ``(2,)`` or ``(B, 2)``.
        cfg: sampling, KDE and probing options.
        generator: randomness; pass a seeded ``torch.Generator`` for reproducible results.
        prior: unnormalized density over controls ``(P, 2) -> (P,)``; uniform if None.
        eps, H, slack_weight: the CLF-QP's decay rate, control cost weights and slack penalty
            (as in :func:`attclf.clf.clf_qp_problem`; eps may be ``(B,)``).
        params: vehicle geometry, bounds and singularity margin.
        solver: the control samples of the state samples, ``(B, N, 3) -> (B, N, 2)``, in place
            of the att-CLF QP (a QP with more rows, e.g. the barrier policy's, which draws the
            samples of its other inputs itself, from ``generator`` after the state draws);
            ``eps, H, slack_weight`` and attention are then the solver's business.

    Returns:
        :class:`PropagationResult` (on ``mean``'s device); unbatched fields for ``(3,)``
        inputs. With ``probes="samples"``, ``u`` is differentiable w.r.t. tensor inputs that
        require grad, through the reparameterized samples and the chosen sample's QP;
        ``control_samples`` and ``state_samples`` too; the KDE fields carry no gradient.

    Raises:
        ValueError: bad shapes or non-finite inputs (names the input).
        CurvilinearSingularityError: see :func:`sample_states`.
        attclf.qp.QPError: from the solver (the relaxed QP is always feasible, so this means
            a numerical failure).
    """
    needs_grad = torch.is_grad_enabled() and any(
        isinstance(x, Tensor) and x.requires_grad for x in (mean, log_var, v, delta, k1, k2, c1, u_ref, eps, H,
                                                              slack_weight))
    x = _checked_inputs(mean, log_var, v, delta, k1, k2, c1, u_ref)
    N = cfg.num_samples
    _check_mean(x.mean, params)
    std, noise, redrawn = _draw_noise(x, N, cfg, generator, params)
    if needs_grad:  # the reparameterized samples and the QP in torch, with autograd
        states, per, u_ref_t = _samples_with_grad(mean, log_var, (v, delta, k1, k2, c1), u_ref, noise, x)
    else:
        states, per, u_ref_t = _samples(x, std, noise)
    if solver is None:
        controls = _solve(states, per, u_ref_t, N, eps, H, slack_weight, params, x.torch_dtype)  # (B, N, 2)
    else:
        controls = solver(states)
        if controls.shape != (x.B, N, CONTROL_DIM):
            raise ValueError(f"solver must return controls (B, N, 2) = {(x.B, N, CONTROL_DIM)}, "
                             f"got {tuple(controls.shape)}")
    return _result(controls, states, x, cfg, prior, params, needs_grad, redrawn)


@dataclass(frozen=True)
class _Checked:
    """The inputs of :func:`propagate`, checked, in NumPy and batched: ``mean, log_var (B, 3)``,
    ``per`` the five ``(B,)`` arrays ``v, delta, k1, k2, c1``, ``u_ref (B, 2)``; whether the
    input was one estimate, its device and floating dtype."""

    mean: np.ndarray
    log_var: np.ndarray
    per: list[np.ndarray]
    u_ref: np.ndarray
    unbatched: bool
    device: torch.device
    torch_dtype: torch.dtype

    @property
    def B(self) -> int:
        return int(self.mean.shape[0])


def _checked_inputs(mean: Array, log_var: Array, v: Array | float, delta: Array | float, k1: Array | float,
                    k2: Array | float, c1: Array | float, u_ref: Array) -> _Checked:
    """Stage 1: shapes, dtype, finiteness and positive attention (Sec. 4.1), one test for all
    and the messages on failure only."""
    device = mean.device if isinstance(mean, Tensor) else torch.device("cpu")
    torch_dtype = mean.dtype if isinstance(mean, Tensor) else torch.from_numpy(np.asarray(mean)).dtype
    if not torch_dtype.is_floating_point:
        raise ValueError(f"mean must be a floating-point tensor, got {torch_dtype}")
    dtype: np.dtype = _NP_DTYPE.get(torch_dtype) or torch.empty(0, dtype=torch_dtype).numpy().dtype
    mean_np, log_var_np = _np(mean, dtype), _np(log_var, dtype)
    unbatched = mean_np.ndim == 1
    mean_b = mean_np[None] if unbatched else mean_np
    log_var_b = log_var_np[None] if log_var_np.ndim == 1 else log_var_np
    if mean_b.ndim != 2 or mean_b.shape[-1] != 3 or log_var_b.shape != mean_b.shape:
        raise ValueError(f"mean and log_var must both be (3,) or (B, 3) for (d, mu, kappa), got "
                         f"{tuple(mean_np.shape)} and {tuple(log_var_np.shape)}")
    B = mean_b.shape[0]
    per_np = [_per_batch(n, x, B, dtype) for n, x in (("v", v), ("delta", delta), ("k1", k1), ("k2", k2), ("c1", c1))]
    u_ref_b = _np(u_ref, dtype)
    u_ref_b = np.tile(u_ref_b, (B, 1)) if u_ref_b.shape == (CONTROL_DIM,) else u_ref_b
    if u_ref_b.shape != (B, CONTROL_DIM):
        raise ValueError(f"u_ref must be (2,) or (B, 2) with B = {B}, got {tuple(u_ref_b.shape)}")
    # One finiteness and one positivity test for everything; the messages on failure only.
    if not np.isfinite(np.concatenate([mean_b.ravel(), log_var_b.ravel(), u_ref_b.ravel()] + per_np)).all():
        for name, t in zip(("mean (d, mu, kappa)", "log_var (d, mu, kappa)", "v", "delta", "k1", "k2", "c1", "u_ref"),
                           [mean_b, log_var_b] + per_np + [u_ref_b]):
            _check_finite(name, t)
    if not np.concatenate(per_np[2:]).min() > 0:
        for name, a in zip(("k1", "k2", "c1"), per_np[2:]):
            if not (a > 0).all():
                raise ValueError(f"attention {name} must be positive (Sec. 4.1), got min {float(a.min()):.4g}")
    return _Checked(mean_b, log_var_b, per_np, u_ref_b, unbatched, device, torch_dtype)


def _draw_noise(x: _Checked, N: int, cfg: UncertaintyConfig, generator: torch.Generator | None,
                params: VehicleParams) -> tuple[np.ndarray | None, np.ndarray | None, int]:
    """Stage 2: ``std (B, 3)`` and the standard-normal draws ``(B, N, 3)`` that keep the samples
    off the singularity, and how many were redrawn; ``(None, None, 0)`` for one sample (the mean)."""
    if N == 1:
        return None, None, 0
    with np.errstate(over="ignore"):
        std = np.exp(0.5 * x.log_var)
    _check_finite("exp(0.5 * log_var) (log_var too large)", std)
    noise, redrawn = _sample_noise(x.mean, std, N, cfg, generator, params, x.torch_dtype)
    return std, noise, redrawn


def _samples(x: _Checked, std: np.ndarray | None, noise: np.ndarray | None) -> tuple[Tensor, list[Tensor], Tensor]:
    """Stage 3 without gradients: the state samples ``(B, N, 3)``, the five ``(B,)`` QP inputs
    and ``u_ref (B, 2)`` as CPU tensors of the NumPy arrays."""
    if std is None or noise is None:
        states = torch.from_numpy(x.mean[:, None].copy())
    else:
        states = torch.from_numpy(x.mean[:, None] + std[:, None] * noise)
    return states, [torch.from_numpy(a) for a in x.per], torch.from_numpy(np.ascontiguousarray(x.u_ref))


def _samples_with_grad(mean: Array, log_var: Array, per: tuple[Array | float, ...], u_ref: Array,
                       noise: np.ndarray | None, x: _Checked) -> tuple[Tensor, list[Tensor], Tensor]:
    """Stage 3 with gradients: the reparameterized samples ``mean + exp(log_var / 2) * noise``
    and the QP inputs as torch tensors on the inputs' device, differentiable w.r.t. them."""
    B = x.B

    def as_t(a: Array | float) -> Tensor:
        return torch.as_tensor(a, dtype=x.torch_dtype, device=x.device)

    mean_t, log_var_t = as_t(mean).reshape(B, 3), as_t(log_var).reshape(B, 3)
    states = mean_t.unsqueeze(1) if noise is None else \
        mean_t.unsqueeze(1) + torch.exp(0.5 * log_var_t).unsqueeze(1) * torch.from_numpy(noise).to(x.device)
    per_t = [as_t(a).reshape(-1).expand(B) if _is_scalar(a) else as_t(a).reshape(B) for a in per]
    return states, per_t, as_t(u_ref).expand(B, CONTROL_DIM)


def _result(controls: Tensor, states: Tensor, x: _Checked, cfg: UncertaintyConfig, prior: Prior | None,
            params: VehicleParams, needs_grad: bool, redrawn: int) -> PropagationResult:
    """Stage 4: the KDE over the control samples, its most likely probe (eq. 11) and, with
    ``probes="samples"`` under autograd, the chosen sample's gradient attached to ``u``."""
    c_np = controls.detach().cpu().numpy()
    if not np.isfinite(c_np).all():
        raise ValueError("control samples contain non-finite values")
    found = _np_most_likely_control(c_np, cfg, prior, params)
    if x.unbatched:
        found = {key: val[0] for key, val in found.items()}
    out = _wrap(found, x.device)
    if not needs_grad:
        controls, states = controls.detach(), states.detach()
    elif cfg.probes == "samples":
        out["u"] = _attach_grad(out["u"], controls[0] if x.unbatched else controls, out["index"], cfg)
    if x.unbatched:
        controls, states = controls[0], states[0]
    return PropagationResult(control_samples=controls.to(x.device), state_samples=states.to(x.device),
                             num_resampled=redrawn, **out)


_QP_DTYPES: dict[torch.dtype, Literal["float32", "float64"]] = {torch.float32: "float32", torch.float64: "float64"}


@functools.lru_cache(maxsize=64)
def _qp_layer(eps: float, H_a: float, H_omega: float, slack_weight: float, params: VehicleParams,
              dtype: Literal["float32", "float64"]) -> AttCLFQP:
    """The layer for one set of QP constants (built once per set; the layer holds no state).
    The singularity margin is enforced by the sampling and attention checked on the B
    values before the QP, so the layer does not check again."""
    clf = CLFQPConfig(eps=eps, H_a=H_a, H_omega=H_omega, slack_weight=slack_weight)
    return AttCLFQP(AttCLFQPConfig(clf=clf, vehicle=params, dtype=dtype, check=False))


def _solve(states: Tensor, per: list[Tensor], u_ref: Tensor, N: int, eps: Any, H: Any, slack_weight: Any,
           params: VehicleParams, dtype: torch.dtype) -> Tensor:
    """The ``B*N`` att-CLF QPs of the samples as one batch -> controls ``(B, N, 2)``."""
    B = states.shape[0]
    flat = states.reshape(B * N, 3)
    rep = (lambda t: t.expand(N)) if B == 1 else (lambda t: t.repeat_interleave(N, dim=0))
    v, delta, k1, k2, c1 = (rep(t) for t in per)
    u_ref_n = u_ref.expand(N, CONTROL_DIM) if B == 1 else u_ref.repeat_interleave(N, dim=0)
    H_ = tuple(H.tolist()) if isinstance(H, Tensor) and not H.requires_grad else H
    constants = (eps, slack_weight) + (tuple(H_) if isinstance(H_, (tuple, list)) else (H_,))
    # s does not enter the CLF.
    x = torch.stack((torch.zeros_like(v), flat[:, SD], flat[:, SMU], v, delta), dim=-1)
    if all(_is_scalar(c) and not (isinstance(c, Tensor) and c.requires_grad) for c in constants) \
            and isinstance(H_, (tuple, list)) and dtype in _QP_DTYPES:
        # The common case: one layer call for all samples.
        layer = _qp_layer(float(eps), float(H_[0]), float(H_[1]), float(slack_weight), params, _QP_DTYPES[dtype])
        u, _ = layer(x, flat[:, SKAPPA], torch.stack((k1, k2, c1), dim=-1), u_ref_n)
        return u.reshape(B, N, CONTROL_DIM)
    # Per-batch eps or tensor-valued QP constants: build the QP here.
    eps_t = torch.as_tensor(eps, dtype=dtype)
    if eps_t.ndim == 1 and eps_t.shape == (B,):
        eps_t = eps_t.repeat_interleave(N)
    terms = lane_keeping_clf(x, flat[:, SKAPPA], k1, k2, c1, params, check=False)
    Q, p, G, h = clf_qp_problem(terms, u_ref_n, eps_t, params, H, slack_weight)
    return solve_qp(Q, p, G, h)[:, :CONTROL_DIM].reshape(B, N, CONTROL_DIM)


# --------------------------------------------------------------------------- policy wrapper


class UncertaintyPropagation:
    """Stateful wrapper for the policies: owns a seeded generator and the QP constants.

    ``prop(heads)`` takes any object with the attributes ``d_mean, d_logvar, mu_mean,
    mu_logvar, kappa_mean, kappa_logvar, k1, k2, c1, v, delta`` (tensors of one leading shape
    ``(...)``, e.g. ``(1, 1)`` at a control step) and ``u_ref (..., 2)`` -- the fields of
    :class:`attclf.policies.heads.HeadOutputs` -- and returns a :class:`PropagationResult`
    batched over the flattened leading dimensions. :meth:`control` returns just ``u (..., 2)``.

    Args:
        cfg: propagation options (``cfg.seed`` seeds the generator).
        prior: unnormalized control density, uniform if None.
        clf: CLF-QP constants ``eps, H_a, H_omega, slack_weight`` (its k1, k2, c1 are not
            used: attention comes from the heads; E2E-CLF's heads carry its fixed ones).
        params: vehicle parameters.
        dtype: precision of sampling, QP and KDE (the network may be float32).
    """

    FIELDS = ("d_mean", "d_logvar", "mu_mean", "mu_logvar", "kappa_mean", "kappa_logvar",
              "k1", "k2", "c1", "v", "delta", "u_ref")

    def __init__(self, cfg: UncertaintyConfig = UncertaintyConfig(), prior: Prior | None = None, *,
                 clf: CLFQPConfig = _DEFAULT_QP, params: VehicleParams = VehicleParams(),
                 dtype: torch.dtype = torch.float64) -> None:
        self.cfg, self.prior, self.clf, self.params, self.dtype = cfg, prior, clf, params, dtype
        self.generator = torch.Generator()
        self.last: PropagationResult | None = None
        self.reset()

    def reset(self) -> None:
        """Reseed, so an episode replays exactly."""
        self.generator.manual_seed(self.cfg.seed)
        self.last = None

    def __call__(self, heads: Any, **overrides: Any) -> PropagationResult:
        """``overrides`` replace head fields by name (e.g. ``k1=0.8``)."""
        grad = torch.is_grad_enabled()
        c = self.clf
        fast = None if overrides else self._gather(heads, grad)
        if fast is not None:  # a control step: all fields in one array
            a, u_ref = fast
            self.last = propagate(a[[0, 2, 4]].T, a[[1, 3, 5]].T, a[9], a[10], a[6], a[7], a[8], u_ref, self.cfg,
                                  self.generator, prior=self.prior, eps=c.eps, H=(c.H_a, c.H_omega),
                                  slack_weight=c.slack_weight, params=self.params)
            return self.last
        values: dict[str, Array] = {}
        for name in self.FIELDS:
            value = overrides[name] if name in overrides else getattr(heads, name, None)
            if value is None:
                raise ValueError(f"uncertainty propagation needs head output {name!r}, which is missing or None")
            t: Array
            if isinstance(value, Tensor) and value.requires_grad and grad:
                t = value.to(self.dtype)
            else:  # no gradient: NumPy (the arrays are tiny; a NumPy op is several times cheaper)
                t = _np(value, torch.empty(0, dtype=self.dtype).numpy().dtype)
            values[name] = t.reshape(-1, CONTROL_DIM) if name == "u_ref" else t.reshape(-1)
        B = values["u_ref"].shape[0]
        for name, t in values.items():
            if t.shape[0] != B and _numel(t) != 1:
                raise ValueError(f"head output {name!r} has {t.shape[0]} frames, u_ref has {B}")
        stack = lambda names: _stack([_expand(values[n], B) for n in names])  # noqa: E731
        v, delta, k1, k2, c1 = (_expand(values[n], B) for n in ("v", "delta", "k1", "k2", "c1"))
        self.last = propagate(stack(("d_mean", "mu_mean", "kappa_mean")), stack(("d_logvar", "mu_logvar", "kappa_logvar")),
                              v, delta, k1, k2, c1, values["u_ref"], self.cfg, self.generator, prior=self.prior, eps=c.eps, H=(c.H_a, c.H_omega),
                              slack_weight=c.slack_weight, params=self.params)
        return self.last

    def _gather(self, heads: Any, grad: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """The eleven per-frame fields as one ``(11, B)`` array (FIELDS order) and ``u_ref
        (B, 2)``, when they are CPU tensors of one shape and dtype that need no gradient (one
        stack instead of a conversion per field); None otherwise."""
        fields = [t for name in self.FIELDS if isinstance(t := getattr(heads, name, None), Tensor)]
        if len(fields) != len(self.FIELDS):
            return None
        *scalars, u_ref = fields
        first = scalars[0]
        if (first.device.type != "cpu" or u_ref.shape != (*first.shape, CONTROL_DIM)
                or any(t.shape != first.shape or t.dtype != first.dtype for t in scalars)
                or (grad and any(t.requires_grad for t in fields))):
            return None
        dtype = _NP_DTYPE.get(self.dtype)
        if dtype is None:
            return None
        return (torch.stack(scalars).reshape(len(scalars), -1).numpy().astype(dtype),
                u_ref.reshape(-1, CONTROL_DIM).numpy().astype(dtype))

    def control(self, heads: Any, **overrides: Any) -> Tensor:
        """``u (..., 2)`` over the heads' leading dimensions, in the dtype of ``heads.d_mean``;
        the full result stays in :attr:`last` (for plotting)."""
        ref = overrides.get("d_mean", getattr(heads, "d_mean", None))
        u = self(heads, **overrides).u
        if isinstance(ref, Tensor):
            return u.to(ref.dtype).reshape(*ref.shape, CONTROL_DIM)
        return u


def _numel(t: Any) -> int:
    return t.numel() if isinstance(t, Tensor) else t.size


def _expand(t: Any, B: int) -> Any:
    if t.shape[0] == B:
        return t
    return t.expand(B) if isinstance(t, Tensor) else np.repeat(t, B)


def _stack(ts: list) -> Any:
    if any(isinstance(t, Tensor) for t in ts):
        return torch.stack([torch.as_tensor(t) for t in ts], dim=-1)
    return np.stack(ts, axis=-1)
