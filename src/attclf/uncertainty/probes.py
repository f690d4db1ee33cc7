"""Probing points and the most likely control, the argmax of prior x KDE density (eq. 11).

:func:`control_grid` spans the actuator box; the probes of a propagation step are the control
samples or a grid over their support (or the box), moved onto the support when the KDE is
degenerate. :func:`most_likely_control` runs the KDE on given control samples and returns the
probe maximizing ``log prior + log density`` (in NumPy; only ``u`` carries a gradient, that of
the chosen sample).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from attclf.dynamics import CONTROL_DIM, U_A, U_OMEGA, VehicleParams
from attclf.uncertainty.config import Prior, UncertaintyConfig
from attclf.uncertainty.kde import (
    _degenerate_log_density,
    _np_kde_log_density,
    _np_scott_cov,
    _regular,
)


def control_grid(grid_size: tuple[int, int], params: VehicleParams = VehicleParams(),
                 dtype: torch.dtype = torch.float64) -> Tensor:
    """Grid over the actuator box ``|u_a| <= u_a_max, |u_omega| <= u_omega_max``.

    Returns:
        ``(grid_size[0] * grid_size[1], 2)``, ``u_omega`` varying fastest.
    """
    ua = torch.linspace(-params.u_a_max, params.u_a_max, grid_size[0], dtype=dtype)
    uw = torch.linspace(-params.u_omega_max, params.u_omega_max, grid_size[1], dtype=dtype)
    return torch.cartesian_prod(ua, uw)


# --------------------------------------------------------------------------- argmax (eq. 11)
#
# The argmax runs in NumPy: the arrays are tiny (N <= a few hundred samples, k <= 2),
# where a NumPy op costs ~1 us against ~5-10 us for torch; a control step is batch 1 and
# never needs gradients. The public functions take and return tensors; the only gradient
# kept is the one that matters (the chosen sample's QP solution, see most_likely_control).


def _grid_axis(controls: np.ndarray, dim: int, num: int, cfg: UncertaintyConfig, bound: float) -> np.ndarray:
    """Grid ``(B, num)`` along control ``dim``: the box, or the samples' range padded by three
    kernel standard deviations (Scott factor times the sample std) and kept inside the box."""
    B, N = controls.shape[:2]
    if cfg.grid_extent == "box":
        return np.broadcast_to(_linspace(-bound, bound, num, controls.dtype), (B, num))
    base = _linspace(0.0, 1.0, num, controls.dtype)
    x = controls[..., dim]
    k = len(cfg.kde_dims)
    pad = 3 * x.std(-1, ddof=1, keepdims=True) * N ** (-1.0 / (k + 4)) if N >= 2 else np.zeros((B, 1), controls.dtype)
    lo = np.maximum(x.min(-1, keepdims=True) - pad, -bound)
    hi = np.minimum(x.max(-1, keepdims=True) + pad, bound)
    return lo + (hi - lo) * base


def _linspace(lo: float, hi: float, num: int, dtype: np.dtype) -> np.ndarray:
    """``torch.linspace`` (its values, which :func:`control_grid` uses) as a NumPy array."""
    return torch.linspace(lo, hi, num, dtype=torch.from_numpy(np.empty(0, dtype)).dtype).numpy()


def _base_probes(controls: np.ndarray, cfg: UncertaintyConfig, params: VehicleParams) -> np.ndarray:
    """Probes ``(B, P, 2)`` before any degenerate projection (a new array, never ``controls``)."""
    B = controls.shape[0]
    if cfg.probes == "samples":
        probes = controls.copy()
    else:
        uw = _grid_axis(controls, U_OMEGA, cfg.grid_size[1], cfg, params.u_omega_max)  # (B, nw)
        nw = uw.shape[1]
        if cfg.dims == "joint":
            ua = _grid_axis(controls, U_A, cfg.grid_size[0], cfg, params.u_a_max)  # (B, na)
            na = ua.shape[1]
            probes = np.empty((B, na, nw, CONTROL_DIM), controls.dtype)  # u_omega varies fastest, as in control_grid
            probes[..., U_A] = ua[:, :, None]
            probes[..., U_OMEGA] = uw[:, None, :]
            probes = probes.reshape(B, na * nw, CONTROL_DIM)
        else:
            probes = np.zeros((B, nw, CONTROL_DIM), controls.dtype)
            probes[..., U_OMEGA] = uw
    if cfg.dims == "omega":
        # The 1-D KDE says nothing about u_a; the samples' mean is its least-squares estimate.
        probes[..., U_A] = controls[..., U_A].mean(-1, keepdims=True)
    return probes


def _np_most_likely_control(c: np.ndarray, cfg: UncertaintyConfig, prior: Prior | None,
                            params: VehicleParams) -> dict[str, np.ndarray]:
    """:func:`most_likely_control` on ``c (B, N, 2)``, all NumPy."""
    B, N, _ = c.shape
    dims = list(cfg.kde_dims)
    k = len(dims)
    bounds = np.array([params.u_a_max, params.u_omega_max], dtype=c.dtype)
    probes = _base_probes(c, cfg, params)
    P = probes.shape[1]
    kde_samples = c if k == CONTROL_DIM else c[..., dims]
    same = cfg.probes == "samples" and k == CONTROL_DIM  # probes are the samples: whiten once
    kde_probes = kde_samples if same else probes[..., dims]

    rank = np.full(B, k, dtype=np.int64)
    regular = np.zeros(B, dtype=bool)
    if N >= 2:
        kcov = _np_scott_cov(kde_samples)
        # Screen in bound-normalized units (the Scott factor is a common positive scale);
        # the few that fail it get the exact rank decision of _degenerate_log_density.
        regular = _regular(kcov, bounds[dims], N, 10 * cfg.degenerate_tol)
    all_regular = bool(regular[0]) if B == 1 else bool(regular.all())
    if all_regular:
        log_density = _np_kde_log_density(kde_samples, None if same else kde_probes, kcov)
        kernel_cov = kcov
    else:
        log_density = np.empty((B, P), c.dtype)
        kernel_cov = np.zeros((B, k, k), c.dtype)
        if regular.any():
            idx = np.flatnonzero(regular)
            log_density[idx] = _np_kde_log_density(kde_samples[idx], kde_probes[idx], kcov[idx])
            kernel_cov[idx] = kcov[idx]
    for b in () if all_regular else np.flatnonzero(~regular):
        logp, proj, kc, r = _degenerate_log_density(kde_samples[b], kde_probes[b], bounds[dims], cfg.degenerate_tol)
        log_density[b], kernel_cov[b], rank[b] = logp, kc, r
        probes[b][:, dims] = proj

    log_post = log_density.copy()
    if prior is not None:
        flat = torch.from_numpy(probes.reshape(B * P, CONTROL_DIM))
        raw = prior(flat)
        pr = np.asarray(raw.detach().cpu() if isinstance(raw, Tensor) else raw, dtype=c.dtype)
        if pr.shape != (B * P,):
            raise ValueError(f"prior must map (P, 2) -> (P,), got {tuple(pr.shape)} for P = {B * P}")
        if np.isnan(pr).any() or (pr < 0).any():
            raise ValueError("prior returned negative or NaN values; it must be an unnormalized density")
        with np.errstate(divide="ignore"):
            log_post = log_post + np.log(pr.reshape(B, P))
    # Degenerate projection can move grid probes outside the box; they are not controls.
    limit = bounds * (1 + 1e-9)
    if not (np.abs(probes) <= limit).all():
        log_post[(np.abs(probes) > limit).any(-1)] = -math.inf
    index = log_post.argmax(-1)
    best = log_post[np.arange(B), index]
    if not np.isfinite(best).all():  # a NaN anywhere is the argmax, so this catches NaN too
        bad = np.flatnonzero(~np.isfinite(best)).tolist()
        raise ValueError(f"prior x density is zero (or undefined) at every admissible probe for batch index {bad}: "
                         f"the prior excludes all the control samples' support")
    return dict(u=probes[np.arange(B), index], density=np.exp(log_density), probes=probes, log_posterior=log_post,
                kernel_cov=kernel_cov, kde_rank=rank, index=index)


def most_likely_control(controls: Tensor, cfg: UncertaintyConfig, prior: Prior | None = None,
                        params: VehicleParams = VehicleParams()) -> dict[str, Tensor]:
    """Eq. 10-11 on given control samples: KDE, then argmax of prior x density over probes.

    Args:
        controls: ``(N, 2)`` or ``(B, N, 2)`` control samples ``(u_a, u_omega)``.
        cfg: probing and KDE options.
        prior: unnormalized density ``(P, 2) -> (P,)``, non-negative; uniform if None. It is
            called with a CPU tensor of the controls' dtype.
        params: actuator bounds (grid and admissible probes).

    Returns:
        dict with ``u, density, probes, log_posterior, kernel_cov, kde_rank, index`` shaped as
        in :class:`PropagationResult`, on the controls' device. Computed in NumPy; only ``u``
        carries a gradient: with ``probes="samples"`` it is the chosen sample's (for
        ``dims="omega"``: its ``u_omega``, and the samples' mean ``u_a``).

    Raises:
        ValueError: non-finite controls, a prior of the wrong shape, negative or NaN, or a
            prior that is zero at every admissible probe.
    """
    unbatched = controls.ndim == 2
    if unbatched:
        controls = controls.unsqueeze(0)
    if controls.ndim != 3 or controls.shape[-1] != CONTROL_DIM or controls.shape[1] < 1:
        raise ValueError(f"controls must have shape (N, 2) or (B, N, 2) with N >= 1, got {tuple(controls.shape)}")
    c = controls.detach().cpu().numpy()
    if not np.isfinite(c).all():
        raise ValueError("control samples contain non-finite values")
    out = _wrap(_np_most_likely_control(c, cfg, prior, params), controls.device)
    if cfg.probes == "samples" and controls.requires_grad and torch.is_grad_enabled():
        out["u"] = _attach_grad(out["u"], controls, out["index"], cfg)
    if unbatched:
        out = {key: val[0] for key, val in out.items()}
    return out


def _wrap(arrays: dict[str, np.ndarray], device: torch.device) -> dict[str, Tensor]:
    out = {key: torch.from_numpy(np.asarray(val)) for key, val in arrays.items()}
    return out if device.type == "cpu" else {key: val.to(device) for key, val in out.items()}


def _attach_grad(u: Tensor, controls: Tensor, index: Tensor, cfg: UncertaintyConfig) -> Tensor:
    """``u`` with its values, and the gradient of the chosen sample's control (straight
    through). ``controls (B, N, 2)`` or ``(N, 2)`` with ``index (B,)`` or ``()``."""
    index = index.to(controls.device)
    if controls.ndim == 2:
        chosen = controls[index]
    else:
        chosen = controls[torch.arange(controls.shape[0], device=controls.device), index]
    if cfg.dims == "omega":
        chosen = torch.stack((controls[..., U_A].mean(-1), chosen[..., U_OMEGA]), dim=-1)
    return chosen + (u.to(chosen.dtype) - chosen).detach()
