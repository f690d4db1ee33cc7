"""Uncertainty propagation from sampled state estimates to the most likely control (Sec. 4.2).

The image policies predict a Gaussian (mean and log-variance, Kendall & Gal 2017) for each of
``d`` [m], ``mu`` [rad] and ``kappa`` [1/m]. A single QP at the mean lets the CLF row switch
on and off with the estimate's noise; instead we

1. draw ``N`` state samples ``(d, mu, kappa)_i`` from those Gaussians (``N = 1``: the mean),
2. solve the ``N`` att-CLF QPs as one batch (``lane_keeping_clf`` -> ``clf_qp_matrices`` ->
   ``attclf.qp.solve_qp``), giving controls ``u*_i = (u_a, u_omega)_i``,
3. turn them into a density with a Gaussian KDE, bandwidth by Scott's rule (eq. 10),
   identical to ``scipy.stats.gaussian_kde`` (kernel covariance = data covariance times
   ``N**(-2/(k+4))``, ``k`` the KDE dimension), jointly over ``(u_a, u_omega)``
   (``dims="joint"``) or on ``u_omega`` alone (``dims="omega"``),
4. return ``argmax_{u in U} prior(u) * p(u | x, z)`` over probing points ``U`` (eq. 11): the
   samples themselves (``probes="samples"``) or a grid over the actuator box
   (``probes="grid"``). The prior is uniform unless a callable is given.

Degenerate KDEs are handled explicitly rather than with jitter (scipy raises on them):

* all samples equal (e.g. every QP saturates the same bounds, or ``N = 1``): the density is
  a point mass; the control is that common value and every probe is moved onto it.
* a singular covariance in one direction (e.g. all ``u_omega`` at the bound while ``u_a``
  varies, or ``N = 2``, whose two points always lie on a line): the density is supported on
  a line; the KDE is the 1-D KDE of the samples' coordinate along that line and probes are
  projected onto it (grid probes that land outside the actuator box are excluded).

A direction counts as degenerate when the samples' standard deviation along it, in units of
the actuator bounds, is below ``UncertaintyConfig.degenerate_tol``.

Samples with ``1 - d*kappa`` below the singularity margin lie where the curvilinear frame
(and with it the CLF) does not exist. They are redrawn, i.e. the state distribution is the
Gaussian truncated to the admissible set (``singularity="resample"``, the count is reported
as ``num_resampled``), or the call raises (``singularity="raise"``). Nothing is clipped.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Literal

import numpy as np
import torch
from scipy.spatial.distance import cdist
from torch import Tensor

from attclf.clf import lane_keeping_clf
from attclf.control.clf_qp import CLFQPConfig, clf_qp_matrices
from attclf.dynamics import CONTROL_DIM, U_A, U_OMEGA, CurvilinearSingularityError, VehicleParams

__all__ = [
    "Prior",
    "PropagationResult",
    "UncertaintyConfig",
    "UncertaintyPropagation",
    "control_grid",
    "kde_log_density",
    "most_likely_control",
    "plot_propagation",
    "propagate",
    "sample_states",
    "scott_kernel_covariance",
]

# Index of d, mu, kappa in the sampled state vector (N, 3).
SD, SMU, SKAPPA = range(3)
SAMPLED_NAMES = ("d", "mu", "kappa")

Prior = Callable[[Tensor], Tensor]
"""An unnormalized density over controls: ``u (P, 2) -> (P,)``, non-negative, pointwise."""

_DEFAULT_QP = CLFQPConfig()
# Eigenvalue ratio below which a sample covariance is singular (std ratio 1e-6).
_COND_TOL = 1e-12


@dataclass(frozen=True)
class UncertaintyConfig:
    """Uncertainty propagation of Sec. 4.2.

    Attributes:
        num_samples: state samples N per step; 1 means the QP at the mean (propagation off).
        dims: KDE over both controls ("joint") or over the steering rate only ("omega"; the
            returned u_a is then the mean of the samples' u_a).
        probes: probing points of eq. 11: the control samples ("samples") or a grid over the
            actuator box ("grid").
        grid_size: grid points along (u_a, u_omega); with dims="omega" only the second is used.
        grid_extent: what the grid spans: the samples' range padded by 3 kernel standard
            deviations, within the actuator box ("support"), or the whole actuator box ("box";
            a fixed grid, but one that misses the density when a kernel is narrower than the
            grid spacing, which happens for u_a: its samples often spread by ~1e-4 m/s^2).
        singularity: what to do with state samples where 1 - d*kappa is below the margin:
            redraw them ("resample", a truncated Gaussian) or raise ("raise").
        max_resample_rounds: redraw rounds before giving up with an error.
        degenerate_tol: a KDE direction whose sample standard deviation, relative to the
            actuator bound, is below this is treated as having zero variance.
        seed: seed of the generator that UncertaintyPropagation owns (reset() reseeds it).
    """

    num_samples: int = 50
    dims: Literal["joint", "omega"] = "joint"
    probes: Literal["samples", "grid"] = "samples"
    grid_size: tuple[int, int] = (29, 101)
    grid_extent: Literal["support", "box"] = "support"
    singularity: Literal["resample", "raise"] = "resample"
    max_resample_rounds: int = 20
    degenerate_tol: float = 1e-9
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.num_samples, int) and 1 <= self.num_samples <= 100_000):
            raise ValueError(f"UncertaintyConfig.num_samples must be an int in [1, 100000], got {self.num_samples!r}")
        if self.dims not in ("joint", "omega"):
            raise ValueError(f"UncertaintyConfig.dims must be 'joint' or 'omega', got {self.dims!r}")
        if self.probes not in ("samples", "grid"):
            raise ValueError(f"UncertaintyConfig.probes must be 'samples' or 'grid', got {self.probes!r}")
        if (len(self.grid_size) != 2 or not all(isinstance(n, int) and n >= 2 for n in self.grid_size)):
            raise ValueError(f"UncertaintyConfig.grid_size must be two ints >= 2, got {self.grid_size!r}")
        if self.grid_extent not in ("support", "box"):
            raise ValueError(f"UncertaintyConfig.grid_extent must be 'support' or 'box', got {self.grid_extent!r}")
        if self.singularity not in ("resample", "raise"):
            raise ValueError(f"UncertaintyConfig.singularity must be 'resample' or 'raise', got {self.singularity!r}")
        if not (isinstance(self.max_resample_rounds, int) and self.max_resample_rounds >= 1):
            raise ValueError(f"UncertaintyConfig.max_resample_rounds must be an int >= 1, got {self.max_resample_rounds!r}")
        if not (math.isfinite(self.degenerate_tol) and 0 < self.degenerate_tol < 1):
            raise ValueError(f"UncertaintyConfig.degenerate_tol must be in (0, 1), got {self.degenerate_tol!r}")

    @property
    def kde_dims(self) -> tuple[int, ...]:
        """Control indices the KDE runs over."""
        return (U_A, U_OMEGA) if self.dims == "joint" else (U_OMEGA,)


@dataclass
class PropagationResult:
    """Output of :func:`propagate`. Shapes for one state estimate; a batch of B estimates
    adds a leading ``B`` to every field.

    Attributes:
        u: the most likely control ``(2,)`` = ``(u_a [m/s^2], u_omega [rad/s])``, eq. 11.
        control_samples: QP solutions ``(N, 2)``, one per state sample.
        state_samples: ``(N, 3)`` = ``(d [m], mu [rad], kappa [1/m])``.
        density: KDE density ``p(u | x, z)`` at the probes ``(P,)`` (prior not applied), in
            units of the KDE's support (1/(m/s^2 * rad/s) jointly, 1/(rad/s) for omega). A
            point mass reports 1; a line-supported KDE reports its 1-D density along the line.
        probes: probing points ``(P, 2)`` (moved onto the support when the KDE is degenerate).
        log_posterior: ``log prior(u) + log p(u | x, z)`` at the probes ``(P,)``; ``-inf``
            where excluded.
        kernel_cov: kernel covariance (Scott bandwidth) ``(k, k)``; zero for a point mass and
            rank one for a line-supported KDE.
        kde_rank: rank of the control samples' covariance (``()`` int tensor): ``k`` for a
            regular KDE, fewer when degenerate.
        index: index of the winning probe (``()`` long tensor).
        num_resampled: state samples redrawn for the singularity margin (over the batch).
    """

    u: Tensor
    control_samples: Tensor
    state_samples: Tensor
    density: Tensor
    probes: Tensor
    log_posterior: Tensor
    kernel_cov: Tensor
    kde_rank: Tensor
    index: Tensor
    num_resampled: int = 0


# --------------------------------------------------------------------------- KDE (eq. 10)


def scott_kernel_covariance(samples: Tensor) -> Tensor:
    """Kernel covariance by Scott's rule, as ``scipy.stats.gaussian_kde(samples.T).covariance``.

    Args:
        samples: ``(..., N, k)`` with ``N >= 2``.

    Returns:
        ``(..., k, k)`` = unbiased data covariance times ``N**(-2/(k+4))``.
    """
    n, k = samples.shape[-2:]
    if n < 2:
        raise ValueError(f"Scott's rule needs at least 2 samples, got {n}")
    centered = samples - samples.mean(-2, keepdim=True)
    data_cov = centered.transpose(-1, -2) @ centered / (n - 1)
    return data_cov * n ** (-2.0 / (k + 4))


def kde_log_density(samples: Tensor, points: Tensor, kernel_cov: Tensor | None = None) -> Tensor:
    """Log of the Gaussian KDE ``(1/N) sum_i N(points; samples_i, kernel_cov)``.

    Same value as ``scipy.stats.gaussian_kde(samples.T).logpdf(points.T)`` when
    ``kernel_cov`` is None (Scott's rule).

    Args:
        samples: ``(..., N, k)``.
        points: ``(..., P, k)``.
        kernel_cov: ``(..., k, k)`` positive definite; default Scott's rule.

    Returns:
        ``(..., P)``.
    """
    if kernel_cov is None:
        kernel_cov = scott_kernel_covariance(samples)
    n, k = samples.shape[-2:]
    L = torch.linalg.cholesky(kernel_cov)
    # Whiten both sets with L^{-1} so the kernel becomes isotropic; distances are then taken
    # as explicit differences, not |a|^2 + |b|^2 - 2ab, to keep scipy's round-off.
    eye = torch.eye(k, dtype=L.dtype, device=L.device).expand_as(L)
    Linv_t = torch.linalg.solve_triangular(L, eye, upper=False).transpose(-1, -2)
    ws = samples @ Linv_t
    wp = ws if points is samples else points @ Linv_t
    d2 = ((wp.unsqueeze(-2) - ws.unsqueeze(-3)) ** 2).sum(-1)  # (..., P, N)
    log_norm = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1) + (0.5 * k * math.log(2 * math.pi) + math.log(n))
    return torch.logsumexp(-0.5 * d2, dim=-1) - log_norm.unsqueeze(-1)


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
# Everything below runs in NumPy: the arrays are tiny (N <= a few hundred samples, k <= 2),
# where a NumPy op costs ~1 us against ~5-10 us for torch; a control step is batch 1 and
# never needs gradients. The public functions take and return tensors; the only gradient
# kept is the one that matters (the chosen sample's QP solution, see most_likely_control).


def _np_scott_cov(x: np.ndarray) -> np.ndarray:
    """:func:`scott_kernel_covariance` for ``(B, N, k)`` NumPy arrays."""
    n, k = x.shape[-2:]
    c = x - x.sum(-2, keepdims=True) / n
    return (np.swapaxes(c, -1, -2) @ c) * (n ** (-2.0 / (k + 4)) / (n - 1))


def _np_chol_inv(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(L^{-T}, log det L)`` of ``cov (B, k, k)``, k in {1, 2}, closed form (the 2x2
    Cholesky is what LAPACK computes; no per-call LAPACK overhead)."""
    B, k = cov.shape[:2]
    if B == 1:  # a control step: Python floats, a few ns per operation
        a = math.sqrt(cov[0, 0, 0])
        if k == 1:
            return np.array([[[1.0 / a]]], cov.dtype), np.array([math.log(a)], cov.dtype)
        c = cov[0, 1, 0] / a
        b = math.sqrt(cov[0, 1, 1] - c * c)
        return np.array([[[1.0 / a, -c / (a * b)], [0.0, 1.0 / b]]], cov.dtype), np.array([math.log(a) + math.log(b)], cov.dtype)
    if k == 1:
        a = np.sqrt(cov[:, 0, 0])
        return (1.0 / a)[:, None, None], np.log(a)
    a = np.sqrt(cov[:, 0, 0])
    c = cov[:, 1, 0] / a
    b = np.sqrt(cov[:, 1, 1] - c * c)
    linv_t = np.zeros_like(cov)  # L^{-1} = [[1/a, 0], [-c/(a b), 1/b]], transposed
    linv_t[:, 0, 0] = 1.0 / a
    linv_t[:, 0, 1] = -c / (a * b)
    linv_t[:, 1, 1] = 1.0 / b
    return linv_t, np.log(a) + np.log(b)


def _np_kde_log_density(samples: np.ndarray, points: np.ndarray | None, kcov: np.ndarray) -> np.ndarray:
    """:func:`kde_log_density` for ``samples (B, N, k)``, ``points (B, P, k)`` (None: the
    samples themselves), ``kcov (B, k, k)`` -> ``(B, P)``.

    Squared distances of the whitened points come from ``scipy.spatial.distance.cdist``
    (explicit differences, the same round-off as scipy's KDE, in one C loop)."""
    n, k = samples.shape[-2:]
    linv_t, logdet = _np_chol_inv(kcov)
    ws = samples @ linv_t
    wp = ws if points is None else points @ linv_t
    out = np.empty(wp.shape[:2], np.float64)
    for b in range(ws.shape[0]):
        e = cdist(wp[b], ws[b], "sqeuclidean")  # (P, N)
        e *= -0.5
        if points is None:  # each sample is a probe: its own kernel gives the row maximum, exp(0)
            np.exp(e, out=e)
            out[b] = np.log(e.sum(-1))
        else:
            top = e.max(-1, keepdims=True)
            e -= top
            np.exp(e, out=e)
            out[b] = np.log(e.sum(-1)) + top[:, 0]
    out -= (logdet + (0.5 * k * math.log(2 * math.pi) + math.log(n)))[:, None]
    return out.astype(samples.dtype, copy=False)


def _np_eigvalsh2(c: np.ndarray) -> np.ndarray:
    """Eigenvalues ``(B, k)`` of symmetric ``(B, k, k)``, k in {1, 2}, ascending."""
    if c.shape[-1] == 1:
        return c[:, 0]
    if c.shape[0] == 1:
        a, b, d = float(c[0, 0, 0]), float(c[0, 0, 1]), float(c[0, 1, 1])
        m, r = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
        return np.array([[m - r, m + r]])
    a, b, d = c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]
    m, r = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    return np.stack((m - r, m + r), axis=-1)


def _full_rank(evals: np.ndarray, tol: float) -> np.ndarray:
    """Which eigenvalues ``(..., k)`` of a bound-normalized sample covariance count as nonzero.

    Absolute: standard deviation above ``tol``. Relative: eigenvalues below ``_COND_TOL``
    times the largest are round-off (an eigensolver resolves a 2x2 covariance only to about
    1e-16 of its largest eigenvalue, so two exactly collinear samples can show ~1e-17).
    """
    if evals.ndim == 2 and evals.shape[0] == 1:  # Python floats for one element
        e = evals[0].tolist()
        top = max(e)
        return np.array([[math.sqrt(max(x, 0.0)) > tol and x > _COND_TOL * top for x in e]])
    top = evals.max(-1, keepdims=True)
    return (np.sqrt(np.maximum(evals, 0)) > tol) & (evals > _COND_TOL * top)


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


def _degenerate_log_density(kde_samples: np.ndarray, kde_probes: np.ndarray, scale: np.ndarray,
                            tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """KDE of one element whose sample covariance may be singular.

    Args:
        kde_samples: ``(N, k)``; kde_probes: ``(P, k)``; scale: ``(k,)`` actuator bounds.

    Returns:
        log density ``(P,)``, projected probes ``(P, k)``, kernel covariance ``(k, k)``, rank.
    """
    n, k = kde_samples.shape
    mean = kde_samples.mean(0)
    if n < 2:
        rank, evecs = 0, np.zeros((k, 0), kde_samples.dtype)
    else:
        # Rank decision in bound-normalized units, so u_a [m/s^2] and u_omega [rad/s] compare.
        z = (kde_samples - mean) / scale
        evals, evecs_n = np.linalg.eigh(z.T @ z / (n - 1))
        keep = _full_rank(evals, tol)
        rank = int(keep.sum())
        evecs = evecs_n[:, keep] * scale[:, None]  # back to control units
        evecs = evecs / np.linalg.norm(evecs, axis=0, keepdims=True) if rank else evecs
    if rank == k:
        kcov = _np_scott_cov(kde_samples[None])
        return _np_kde_log_density(kde_samples[None], kde_probes[None], kcov)[0], kde_probes, kcov[0], rank
    # Support is the affine span mean + span(evecs); move probes onto it.
    t_probes = (kde_probes - mean) @ evecs  # (P, rank)
    probes = mean + t_probes @ evecs.T
    if rank == 0:
        return np.zeros(kde_probes.shape[0], kde_probes.dtype), probes, np.zeros((k, k), kde_probes.dtype), 0
    t_samples = ((kde_samples - mean) @ evecs)[None]
    kcov_r = _np_scott_cov(t_samples)
    logp = _np_kde_log_density(t_samples, t_probes[None], kcov_r)[0]
    return logp, probes, evecs @ kcov_r[0] @ evecs.T, rank


def _regular(kcov: np.ndarray, scale: np.ndarray, n: int, tol: float) -> np.ndarray:
    """``(B,)`` bool: the kernel covariances ``(B, k, k)`` have full rank by the test of
    :func:`_full_rank` on the bound-normalized sample covariance (``scale`` the bounds)."""
    k = kcov.shape[-1]
    factor = n ** (2.0 / (k + 4))  # undo Scott's factor: the sample covariance
    if kcov.shape[0] == 1:  # Python floats for one element
        if k == 1:
            e = [float(kcov[0, 0, 0]) * factor / float(scale[0]) ** 2]
        else:
            sa, sw = float(scale[0]), float(scale[1])
            a, b, d = (float(kcov[0, 0, 0]) * factor / (sa * sa), float(kcov[0, 0, 1]) * factor / (sa * sw),
                       float(kcov[0, 1, 1]) * factor / (sw * sw))
            m, r = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
            e = [m - r, m + r]
        top = max(e)
        return np.array([all(math.sqrt(max(x, 0.0)) > tol and x > _COND_TOL * top for x in e)])
    evals = _np_eigvalsh2(kcov / np.outer(scale, scale)) * factor
    return _full_rank(evals, tol).all(-1)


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
        pr = prior(flat)
        pr = np.asarray(pr.detach().cpu() if isinstance(pr, Tensor) else pr, dtype=c.dtype)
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


# --------------------------------------------------------------------------- sampling


def _check_finite(name: str, value: np.ndarray) -> None:
    if not np.isfinite(value).all():
        raise ValueError(f"{name} has non-finite entries: {np.asarray(value).reshape(-1)[:8].tolist()}")


def _np(value: Any, dtype: np.dtype) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=dtype)


def _sample_noise(mean: np.ndarray, std: np.ndarray, num_samples: int, cfg: UncertaintyConfig,
                  generator: torch.Generator | None, params: VehicleParams,
                  torch_dtype: torch.dtype) -> tuple[np.ndarray, int]:
    """Standard-normal noise ``(B, N, 3)`` such that ``mean + std * noise`` respects the
    singularity margin (redrawn entries replaced, see :func:`sample_states`), and the number
    of redrawn samples. The draws come from ``torch.randn(generator)``."""
    margin = params.singularity_margin
    B = mean.shape[0]
    shape = (B, num_samples, 3)

    def bad(noise: np.ndarray) -> np.ndarray:
        x = mean[:, None] + std[:, None] * noise
        return ~(1 - x[..., SD] * x[..., SKAPPA] >= margin)

    noise = torch.randn(shape, generator=generator, dtype=torch_dtype).numpy()
    redrawn = 0
    for _ in range(cfg.max_resample_rounds):
        mask = bad(noise)
        count = int(mask.sum())
        if count == 0:
            return noise, redrawn
        if cfg.singularity == "raise":
            break
        redrawn += count
        fresh = torch.randn(shape, generator=generator, dtype=torch_dtype).numpy()
        noise = np.where(mask[..., None], fresh, noise)
    mask = bad(noise)
    count = int(mask.sum())
    if count == 0:
        return noise, redrawn
    x = mean[:, None] + std[:, None] * noise
    worst = float((1 - x[..., SD] * x[..., SKAPPA]).min())
    what = ("sampled" if cfg.singularity == "raise"
            else f"after {cfg.max_resample_rounds} redraw rounds,")
    raise CurvilinearSingularityError(
        f"{what} {count} of {B * num_samples} state samples have 1 - d*kappa < margin {margin} (min {worst:.4g}); "
        f"the predicted variance of d or kappa puts too much mass past the singularity")


def _check_mean(mean: np.ndarray, params: VehicleParams) -> None:
    margin = params.singularity_margin
    bad = ~(1 - mean[:, SD] * mean[:, SKAPPA] >= margin)
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        raise CurvilinearSingularityError(
            f"mean state estimate has 1 - d*kappa = {float(1 - mean[b, SD] * mean[b, SKAPPA]):.4g} < margin {margin} "
            f"(batch index {b}, d = {float(mean[b, SD]):.4g}, kappa = {float(mean[b, SKAPPA]):.4g})")


def sample_states(mean: Tensor, log_var: Tensor, num_samples: int, cfg: UncertaintyConfig,
                  generator: torch.Generator | None = None,
                  params: VehicleParams = VehicleParams()) -> tuple[Tensor, int]:
    """Draw state samples ``(d, mu, kappa)`` from independent Gaussians.

    Args:
        mean: ``(B, 3)`` means of ``(d [m], mu [rad], kappa [1/m])``.
        log_var: ``(B, 3)`` log-variances.
        num_samples: N; 1 returns the mean (no randomness consumed).
        cfg: singularity handling.
        generator: the randomness (``None``: torch's global generator).
        params: singularity margin.

    Returns:
        samples ``(B, N, 3)`` (``mean + exp(0.5 log_var) * noise``, differentiable w.r.t.
        both) and the number redrawn for the singularity margin.

    Raises:
        CurvilinearSingularityError: the mean violates the margin, or (``"raise"``) a sample
            does, or samples still do after ``max_resample_rounds`` redraws.
    """
    dtype = mean.detach().cpu().numpy().dtype
    mean_np = _np(mean, dtype)
    _check_mean(mean_np, params)
    if num_samples == 1:
        return mean.unsqueeze(1), 0
    with np.errstate(over="ignore"):
        std_np = np.exp(0.5 * _np(log_var, dtype))
    _check_finite("exp(0.5 * log_var) (log_var too large)", std_np)
    noise, redrawn = _sample_noise(mean_np, std_np, num_samples, cfg, generator, params, mean.dtype)
    noise_t = torch.from_numpy(noise).to(mean.device)
    return mean.unsqueeze(1) + torch.exp(0.5 * log_var).unsqueeze(1) * noise_t, redrawn


# --------------------------------------------------------------------------- propagate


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


_NP_DTYPE = {torch.float64: np.dtype(np.float64), torch.float32: np.dtype(np.float32),
             torch.float16: np.dtype(np.float16)}


def propagate(mean: Tensor, log_var: Tensor, v: Tensor | float, delta: Tensor | float,
              k1: Tensor | float, k2: Tensor | float, c1: Tensor | float, u_ref: Tensor,
              cfg: UncertaintyConfig = UncertaintyConfig(), generator: torch.Generator | None = None, *,
              prior: Prior | None = None, eps: Tensor | float = _DEFAULT_QP.eps,
              H: tuple[float, float] | Tensor = (_DEFAULT_QP.H_a, _DEFAULT_QP.H_omega),
              slack_weight: float | Tensor = _DEFAULT_QP.slack_weight,
              params: VehicleParams = VehicleParams()) -> PropagationResult:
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
            (as in :func:`attclf.control.clf_qp.clf_qp_matrices`; eps may be ``(B,)``).
        params: vehicle geometry, bounds and singularity margin.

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
    device = mean.device if isinstance(mean, Tensor) else torch.device("cpu")
    torch_dtype = mean.dtype if isinstance(mean, Tensor) else torch.from_numpy(np.asarray(mean)).dtype
    if not torch_dtype.is_floating_point:
        raise ValueError(f"mean must be a floating-point tensor, got {torch_dtype}")
    dtype = _NP_DTYPE.get(torch_dtype) or torch.empty(0, dtype=torch_dtype).numpy().dtype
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

    N = cfg.num_samples
    _check_mean(mean_b, params)
    if N == 1:
        noise, redrawn = None, 0
    else:
        with np.errstate(over="ignore"):
            std = np.exp(0.5 * log_var_b)
        _check_finite("exp(0.5 * log_var) (log_var too large)", std)
        noise, redrawn = _sample_noise(mean_b, std, N, cfg, generator, params, torch_dtype)

    if needs_grad:  # the reparameterized samples and the QP in torch, with autograd
        as_t = lambda x: torch.as_tensor(x, dtype=torch_dtype, device=device)  # noqa: E731
        mean_t, log_var_t = as_t(mean).reshape(B, 3), as_t(log_var).reshape(B, 3)
        states = mean_t.unsqueeze(1) if N == 1 else \
            mean_t.unsqueeze(1) + torch.exp(0.5 * log_var_t).unsqueeze(1) * torch.from_numpy(noise).to(device)
        per = [as_t(x).reshape(-1).expand(B) if _is_scalar(x) else as_t(x).reshape(B) for x in (v, delta, k1, k2, c1)]
        u_ref_t = as_t(u_ref).expand(B, CONTROL_DIM)
    else:
        states = torch.from_numpy(mean_b[:, None].copy() if N == 1 else mean_b[:, None] + std[:, None] * noise)
        per = [torch.from_numpy(x) for x in per_np]
        u_ref_t = torch.from_numpy(np.ascontiguousarray(u_ref_b))
    controls = _solve(states, per, u_ref_t, N, eps, H, slack_weight, params, torch_dtype)  # (B, N, 2)

    c_np = controls.detach().cpu().numpy()
    if not np.isfinite(c_np).all():
        raise ValueError("control samples contain non-finite values")
    out = _np_most_likely_control(c_np, cfg, prior, params)
    if unbatched:
        out = {key: val[0] for key, val in out.items()}
    out = _wrap(out, device)
    if not needs_grad:
        controls, states = controls.detach(), states.detach()
    elif cfg.probes == "samples":
        out["u"] = _attach_grad(out["u"], controls[0] if unbatched else controls, out["index"], cfg)
    if unbatched:
        controls, states = controls[0], states[0]
    return PropagationResult(control_samples=controls.to(device), state_samples=states.to(device),
                             num_resampled=redrawn, **out)


@functools.lru_cache(maxsize=64)
def _qp_config(eps: float, H_a: float, H_omega: float, slack_weight: float) -> CLFQPConfig:
    return CLFQPConfig(eps=eps, H_a=H_a, H_omega=H_omega, slack_weight=slack_weight)


def _solve(states: Tensor, per: list[Tensor], u_ref: Tensor, N: int, eps: Any, H: Any, slack_weight: Any,
           params: VehicleParams, dtype: torch.dtype) -> Tensor:
    """The ``B*N`` att-CLF QPs of the samples as one batch -> controls ``(B, N, 2)``."""
    B = states.shape[0]
    flat = states.reshape(B * N, 3)
    rep = (lambda t: t.expand(N)) if B == 1 else (lambda t: t.repeat_interleave(N, dim=0))  # noqa: E731
    v, delta, k1, k2, c1 = (rep(t) for t in per)
    u_ref_n = u_ref.expand(N, CONTROL_DIM) if B == 1 else u_ref.repeat_interleave(N, dim=0)
    H_ = tuple(H.tolist()) if isinstance(H, Tensor) and not H.requires_grad else H
    constants = (eps, slack_weight) + (tuple(H_) if isinstance(H_, (tuple, list)) else (H_,))
    if all(_is_scalar(x) and not (isinstance(x, Tensor) and x.requires_grad) for x in constants) \
            and isinstance(H_, (tuple, list)):
        # The common case: one att_clf_qp call for all samples. The singularity margin was
        # enforced by the sampling and attention checked on the B values, so check=False.
        from attclf.policies.att_clf_qp import att_clf_qp  # imported late: no policies import at import time

        clf = _qp_config(float(eps), float(H_[0]), float(H_[1]), float(slack_weight))
        u, _ = att_clf_qp(flat[:, SD], flat[:, SMU], v, delta, flat[:, SKAPPA], k1, k2, c1, u_ref_n, clf, params,
                          dtype, check=False)
        return u.reshape(B, N, CONTROL_DIM)
    # Per-batch eps or tensor-valued QP constants: build the QP here.
    from attclf.qp import solve_qp  # imported late: attclf.qp is optional at import time

    x = torch.stack((torch.zeros_like(v), flat[:, SD], flat[:, SMU], v, delta), dim=-1)
    eps_t = torch.as_tensor(eps, dtype=dtype)
    if eps_t.ndim == 1 and eps_t.shape == (B,):
        eps_t = eps_t.repeat_interleave(N)
    terms = lane_keeping_clf(x, flat[:, SKAPPA], k1, k2, c1, params, check=False)
    Q, p, G, h = clf_qp_matrices(terms, u_ref_n, eps_t, params, H, slack_weight)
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
        values = {}
        for name in self.FIELDS:
            value = overrides[name] if name in overrides else getattr(heads, name, None)
            if value is None:
                raise ValueError(f"uncertainty propagation needs head output {name!r}, which is missing or None")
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
        self.last = propagate(stack(("d_mean", "mu_mean", "kappa_mean")), stack(("d_logvar", "mu_logvar", "kappa_logvar")),
                              *(_expand(values[n], B) for n in ("v", "delta", "k1", "k2", "c1")), values["u_ref"],
                              self.cfg, self.generator, prior=self.prior, eps=c.eps, H=(c.H_a, c.H_omega),
                              slack_weight=c.slack_weight, params=self.params)
        return self.last

    def _gather(self, heads: Any, grad: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """The eleven per-frame fields as one ``(11, B)`` array (FIELDS order) and ``u_ref
        (B, 2)``, when they are CPU tensors of one shape and dtype that need no gradient (one
        stack instead of a conversion per field); None otherwise."""
        fields = [getattr(heads, name, None) for name in self.FIELDS]
        if not all(isinstance(t, Tensor) for t in fields):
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


# --------------------------------------------------------------------------- Fig. 4b


def plot_propagation(result: PropagationResult, path: str | None = None, title: str | None = None,
                     num_points: int = 400):
    """The paper's Fig. 4b: state samples in ``(d, mu)`` (coloured by their ``u_omega``) and
    the density over the steering rate ``u_omega``.

    The right panel shows the 1-D Scott-rule KDE of the samples' ``u_omega`` (the marginal
    view, whatever ``dims`` the propagation used), a histogram of the samples, and the chosen
    ``u_omega``. Takes an unbatched result. Returns the matplotlib Figure; saves it if
    ``path`` is given.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if result.control_samples.ndim != 2:
        raise ValueError("plot_propagation takes an unbatched result; index a batch first")
    states = result.state_samples.detach().cpu().double()
    uw = result.control_samples[:, U_OMEGA].detach().cpu().double()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(9, 3.6))
    sc = ax0.scatter(states[:, SD], states[:, SMU], c=uw, cmap="coolwarm", s=14,
                     vmin=-float(uw.abs().max().clamp(min=1e-6)), vmax=float(uw.abs().max().clamp(min=1e-6)))
    fig.colorbar(sc, ax=ax0, label=r"$u_\omega$ [rad/s]")
    ax0.set_xlabel("d [m]")
    ax0.set_ylabel(r"$\mu$ [rad]")
    ax0.set_title("state samples")
    lo, hi = float(uw.min()), float(uw.max())
    ax1.hist(uw.numpy(), bins=min(30, max(5, uw.numel() // 3)), density=True, alpha=0.3, color="gray", label="samples")
    if uw.numel() >= 2 and hi - lo > 1e-12:
        pad = 0.25 * (hi - lo)
        grid = torch.linspace(lo - pad, hi + pad, num_points, dtype=torch.float64)
        dens = kde_log_density(uw.unsqueeze(-1), grid.unsqueeze(-1)).exp()
        ax1.plot(grid, dens, color="C0", label="KDE (Scott)")
    ax1.axvline(float(result.u[U_OMEGA]), color="C3", ls="--", label=r"most likely $u_\omega$")
    ax1.set_xlabel(r"steering rate $u_\omega$ [rad/s]")
    ax1.set_ylabel("density")
    ax1.set_title("control density")
    ax1.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
