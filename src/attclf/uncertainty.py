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

import math
from dataclasses import dataclass
from typing import Any, Callable, Literal

import torch
from torch import Tensor

from attclf.clf import lane_keeping_clf
from attclf.control.clf_qp import CLFQPConfig, clf_qp_matrices
from attclf.dynamics import CONTROL_DIM, DELTA, MU, STATE_DIM, U_A, U_OMEGA, CurvilinearSingularityError, D
from attclf.dynamics import V as V_IDX
from attclf.dynamics import VehicleParams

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


def _bounds(params: VehicleParams, dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.tensor([params.u_a_max, params.u_omega_max], dtype=dtype, device=device)


def _grid_axis(controls: Tensor, dim: int, num: int, cfg: UncertaintyConfig, bound: float) -> Tensor:
    """Grid ``(B, num)`` along control ``dim``: the box, or the samples' range padded by three
    kernel standard deviations (Scott factor times the sample std) and kept inside the box."""
    B, N = controls.shape[:2]
    if cfg.grid_extent == "box":
        return torch.linspace(-bound, bound, num, dtype=controls.dtype, device=controls.device).expand(B, num)
    base = torch.linspace(0.0, 1.0, num, dtype=controls.dtype, device=controls.device)
    x = controls[..., dim]
    k = len(cfg.kde_dims)
    pad = 3 * x.std(-1, keepdim=True) * N ** (-1.0 / (k + 4)) if N >= 2 else x.new_zeros(B, 1)
    lo = torch.clamp(x.min(-1, keepdim=True).values - pad, min=-bound)
    hi = torch.clamp(x.max(-1, keepdim=True).values + pad, max=bound)
    return lo + (hi - lo) * base


def _base_probes(controls: Tensor, cfg: UncertaintyConfig, params: VehicleParams) -> Tensor:
    """Probes ``(B, P, 2)`` before any degenerate projection."""
    B = controls.shape[0]
    if cfg.probes == "samples":
        probes = controls.clone() if cfg.dims == "omega" else controls
    else:
        uw = _grid_axis(controls, U_OMEGA, cfg.grid_size[1], cfg, params.u_omega_max)  # (B, nw)
        if cfg.dims == "joint":
            ua = _grid_axis(controls, U_A, cfg.grid_size[0], cfg, params.u_a_max)  # (B, na)
            na, nw = ua.shape[1], uw.shape[1]
            # u_omega varies fastest, as in control_grid.
            probes = torch.stack((ua.unsqueeze(-1).expand(B, na, nw), uw.unsqueeze(1).expand(B, na, nw)), dim=-1)
            probes = probes.reshape(B, na * nw, CONTROL_DIM)
        else:
            probes = torch.zeros(B, uw.shape[1], CONTROL_DIM, dtype=controls.dtype, device=controls.device)
            probes[..., U_OMEGA] = uw
    if cfg.dims == "omega":
        # The 1-D KDE says nothing about u_a; the samples' mean is its least-squares estimate.
        probes[..., U_A] = controls[..., U_A].mean(-1, keepdim=True)
    return probes


def _full_rank(evals: Tensor, tol: float) -> Tensor:
    """Which eigenvalues ``(..., k)`` of a bound-normalized sample covariance count as nonzero.

    Absolute: standard deviation above ``tol``. Relative: eigenvalues below ``_COND_TOL``
    times the largest are round-off (an eigensolver resolves a 2x2 covariance only to about
    1e-16 of its largest eigenvalue, so two exactly collinear samples can show ~1e-17).
    """
    top = evals.max(-1, keepdim=True).values
    return (evals.clamp(min=0).sqrt() > tol) & (evals > _COND_TOL * top)


def _degenerate_log_density(kde_samples: Tensor, kde_probes: Tensor, scale: Tensor,
                            tol: float) -> tuple[Tensor, Tensor, Tensor, int]:
    """KDE of one element whose sample covariance may be singular.

    Args:
        kde_samples: ``(N, k)``; kde_probes: ``(P, k)``; scale: ``(k,)`` actuator bounds.

    Returns:
        log density ``(P,)``, projected probes ``(P, k)``, kernel covariance ``(k, k)``, rank.
    """
    n, k = kde_samples.shape
    mean = kde_samples.mean(0)
    if n < 2:
        rank, evecs = 0, kde_samples.new_zeros(k, 0)
    else:
        # Rank decision in bound-normalized units, so u_a [m/s^2] and u_omega [rad/s] compare.
        z = (kde_samples - mean) / scale
        evals, evecs_n = torch.linalg.eigh(z.T @ z / (n - 1))
        keep = _full_rank(evals, tol)
        rank = int(keep.sum())
        evecs = evecs_n[:, keep] * scale.unsqueeze(-1)  # back to control units
        evecs = evecs / evecs.norm(dim=0, keepdim=True) if rank else evecs
    if rank == k:
        kcov = scott_kernel_covariance(kde_samples)
        return kde_log_density(kde_samples, kde_probes, kcov), kde_probes, kcov, rank
    # Support is the affine span mean + span(evecs); move probes onto it.
    t_probes = (kde_probes - mean) @ evecs  # (P, rank)
    probes = mean + t_probes @ evecs.T
    if rank == 0:
        return kde_probes.new_zeros(kde_probes.shape[0]), probes, kde_probes.new_zeros(k, k), 0
    t_samples = (kde_samples - mean) @ evecs
    kcov_r = scott_kernel_covariance(t_samples)
    logp = kde_log_density(t_samples, t_probes, kcov_r)
    return logp, probes, evecs @ kcov_r @ evecs.T, rank


def most_likely_control(controls: Tensor, cfg: UncertaintyConfig, prior: Prior | None = None,
                        params: VehicleParams = VehicleParams()) -> dict[str, Tensor]:
    """Eq. 10-11 on given control samples: KDE, then argmax of prior x density over probes.

    Args:
        controls: ``(N, 2)`` or ``(B, N, 2)`` control samples ``(u_a, u_omega)``.
        cfg: probing and KDE options.
        prior: unnormalized density ``(P, 2) -> (P,)``, non-negative; uniform if None.
        params: actuator bounds (grid and admissible probes).

    Returns:
        dict with ``u, density, probes, log_posterior, kernel_cov, kde_rank, index`` shaped as
        in :class:`PropagationResult`.

    Raises:
        ValueError: non-finite controls, a prior of the wrong shape, negative or NaN, or a
            prior that is zero at every admissible probe.
    """
    unbatched = controls.ndim == 2
    if unbatched:
        controls = controls.unsqueeze(0)
    if controls.ndim != 3 or controls.shape[-1] != CONTROL_DIM or controls.shape[1] < 1:
        raise ValueError(f"controls must have shape (N, 2) or (B, N, 2) with N >= 1, got {tuple(controls.shape)}")
    if not torch.isfinite(controls).all():
        raise ValueError("control samples contain non-finite values")
    B, N, _ = controls.shape
    dims = list(cfg.kde_dims)
    bounds = _bounds(params, controls.dtype, controls.device)
    probes = _base_probes(controls, cfg, params)
    P, k = probes.shape[1], len(dims)
    kde_samples = controls if k == CONTROL_DIM else controls[..., dims]
    if cfg.probes == "samples" and k == CONTROL_DIM:
        kde_probes = kde_samples  # same tensor: kde_log_density whitens it once
    else:
        kde_probes = probes[..., dims]

    log_density = controls.new_empty(B, P)
    kernel_cov = controls.new_zeros(B, k, k)
    rank = torch.full((B,), k, dtype=torch.long)
    regular = torch.zeros(B, dtype=torch.bool)
    if N >= 2:
        kcov = scott_kernel_covariance(kde_samples)
        # Cheap screen on the diagonal (std per dim, bound-normalized); full rank check on
        # the few that fail it or that have an ill-conditioned 2x2 covariance.
        centered = (kde_samples - kde_samples.mean(-2, keepdim=True)) / bounds[dims]
        cn = centered.transpose(-1, -2) @ centered / (N - 1)
        evals = torch.linalg.eigvalsh(cn) if k > 1 else cn[..., 0]
        regular = _full_rank(evals, 10 * cfg.degenerate_tol).all(-1)
        if bool(regular.all()):
            log_density = kde_log_density(kde_samples, kde_probes, kcov)
            kernel_cov = kcov
        elif bool(regular.any()):
            idx = regular.nonzero().squeeze(-1)
            log_density[idx] = kde_log_density(kde_samples[idx], kde_probes[idx], kcov[idx])
            kernel_cov[idx] = kcov[idx]
    irregular = (~regular).nonzero().squeeze(-1).tolist()
    if irregular and probes is controls:
        probes = controls.clone()  # projection below must not write into the QP solutions
    for b in irregular:
        logp, proj, kc, r = _degenerate_log_density(kde_samples[b], kde_probes[b], bounds[dims], cfg.degenerate_tol)
        log_density[b], kernel_cov[b], rank[b] = logp, kc, r
        probes[b, :, dims] = proj

    log_post = log_density.clone()
    if prior is not None:
        flat = probes.reshape(B * P, CONTROL_DIM)
        pr = torch.as_tensor(prior(flat), dtype=controls.dtype, device=controls.device)
        if pr.shape != (B * P,):
            raise ValueError(f"prior must map (P, 2) -> (P,), got {tuple(pr.shape)} for P = {B * P}")
        if torch.isnan(pr).any() or (pr < 0).any():
            raise ValueError("prior returned negative or NaN values; it must be an unnormalized density")
        log_post = log_post + torch.log(pr.reshape(B, P))
    # Degenerate projection can move grid probes outside the box; they are not controls.
    slack = 1e-9 * bounds
    outside = (probes.abs() > bounds + slack).any(-1)
    log_post = log_post.masked_fill(outside, -math.inf)
    best = log_post.max(-1)
    if not bool(torch.isfinite(best.values).all()) or torch.isnan(log_post).any():
        bad = (~torch.isfinite(best.values)).nonzero().squeeze(-1).tolist()
        raise ValueError(f"prior x density is zero (or undefined) at every admissible probe for batch index {bad}: "
                         f"the prior excludes all the control samples' support")
    index = best.indices
    u = probes[torch.arange(B), index]
    out = dict(u=u, density=log_density.exp(), probes=probes, log_posterior=log_post,
               kernel_cov=kernel_cov, kde_rank=rank, index=index)
    if unbatched:
        out = {key: val[0] for key, val in out.items()}
    return out


# --------------------------------------------------------------------------- sampling


def _check_finite(name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} has non-finite entries: {value.detach().flatten()[:8].tolist()}")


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
        samples ``(B, N, 3)`` and the number redrawn for the singularity margin.

    Raises:
        CurvilinearSingularityError: the mean violates the margin, or (``"raise"``) a sample
            does, or samples still do after ``max_resample_rounds`` redraws.
    """
    margin = params.singularity_margin

    def bad(x: Tensor) -> Tensor:
        return ~(1 - x[..., SD] * x[..., SKAPPA] >= margin)

    if bad(mean).any():
        b = int(bad(mean).nonzero()[0, 0])
        raise CurvilinearSingularityError(
            f"mean state estimate has 1 - d*kappa = {float(1 - mean[b, SD] * mean[b, SKAPPA]):.4g} < margin {margin} "
            f"(batch index {b}, d = {float(mean[b, SD]):.4g}, kappa = {float(mean[b, SKAPPA]):.4g})")
    if num_samples == 1:
        return mean.unsqueeze(1), 0
    std = torch.exp(0.5 * log_var)
    _check_finite("exp(0.5 * log_var) (log_var too large)", std)
    B = mean.shape[0]
    noise = torch.randn(B, num_samples, 3, generator=generator, dtype=mean.dtype, device=mean.device)
    samples = mean.unsqueeze(1) + std.unsqueeze(1) * noise
    redrawn = 0
    for _ in range(cfg.max_resample_rounds):
        mask = bad(samples)
        count = int(mask.sum())
        if count == 0:
            return samples, redrawn
        if cfg.singularity == "raise":
            break
        redrawn += count
        fresh = torch.randn(B, num_samples, 3, generator=generator, dtype=mean.dtype, device=mean.device)
        samples = torch.where(mask.unsqueeze(-1), mean.unsqueeze(1) + std.unsqueeze(1) * fresh, samples)
    count = int(bad(samples).sum())
    if count == 0:
        return samples, redrawn
    worst = float((1 - samples[..., SD] * samples[..., SKAPPA]).min())
    what = ("sampled" if cfg.singularity == "raise"
            else f"after {cfg.max_resample_rounds} redraw rounds,")
    raise CurvilinearSingularityError(
        f"{what} {count} of {B * num_samples} state samples have 1 - d*kappa < margin {margin} (min {worst:.4g}); "
        f"the predicted variance of d or kappa puts too much mass past the singularity")


# --------------------------------------------------------------------------- propagate


def _per_batch(name: str, value: Tensor | float, B: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.ndim == 2 and t.shape[-1] == 1:
        t = t.squeeze(-1)
    if t.ndim == 0:
        t = t.expand(B)
    if t.shape != (B,):
        raise ValueError(f"{name} must be a scalar, (B,) or (B, 1) with B = {B}, got shape {tuple(t.shape)}")
    _check_finite(name, t)
    return t


def propagate(mean: Tensor, log_var: Tensor, v: Tensor | float, delta: Tensor | float,
              k1: Tensor | float, k2: Tensor | float, c1: Tensor | float, u_ref: Tensor,
              cfg: UncertaintyConfig = UncertaintyConfig(), generator: torch.Generator | None = None, *,
              prior: Prior | None = None, eps: Tensor | float = _DEFAULT_QP.eps,
              H: tuple[float, float] | Tensor = (_DEFAULT_QP.H_a, _DEFAULT_QP.H_omega),
              slack_weight: float | Tensor = _DEFAULT_QP.slack_weight,
              params: VehicleParams = VehicleParams()) -> PropagationResult:
    """Propagate a Gaussian state estimate through the att-CLF QP to the most likely control.

    Args:
        mean: ``(3,)`` or ``(B, 3)`` means of ``(d [m], mu [rad], kappa [1/m])``.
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
        :class:`PropagationResult`; unbatched fields for ``(3,)`` inputs. ``u`` is
        differentiable w.r.t. the inputs through the chosen sample's QP when
        ``probes="samples"`` and ``dims="joint"``; run under ``torch.no_grad()`` at inference.

    Raises:
        ValueError: bad shapes or non-finite inputs (names the input).
        CurvilinearSingularityError: see :func:`sample_states`.
        attclf.qp.QPError: from the solver (the relaxed QP is always feasible, so this means
            a numerical failure).
    """
    from attclf.qp import solve_qp  # imported late: attclf.qp is optional at import time

    unbatched = mean.ndim == 1
    mean_b = mean.unsqueeze(0) if unbatched else mean
    log_var_b = log_var.unsqueeze(0) if log_var.ndim == 1 else log_var
    if mean_b.ndim != 2 or mean_b.shape[-1] != 3 or log_var_b.shape != mean_b.shape:
        raise ValueError(f"mean and log_var must both be (3,) or (B, 3) for (d, mu, kappa), got "
                         f"{tuple(mean.shape)} and {tuple(log_var.shape)}")
    if not mean_b.is_floating_point():
        raise ValueError(f"mean must be a floating-point tensor, got {mean_b.dtype}")
    B, dtype, device = mean_b.shape[0], mean_b.dtype, mean_b.device
    log_var_b = log_var_b.to(dtype)
    _check_finite("mean (d, mu, kappa)", mean_b)
    _check_finite("log_var (d, mu, kappa)", log_var_b)
    v_b, delta_b = (_per_batch(n, x, B, dtype, device) for n, x in (("v", v), ("delta", delta)))
    k1_b, k2_b, c1_b = (_per_batch(n, x, B, dtype, device) for n, x in (("k1", k1), ("k2", k2), ("c1", c1)))
    for name, a in (("k1", k1_b), ("k2", k2_b), ("c1", c1_b)):
        if not bool((a > 0).all()):
            raise ValueError(f"attention {name} must be positive (Sec. 4.1), got min {float(a.min()):.4g}")
    u_ref_b = torch.as_tensor(u_ref, dtype=dtype, device=device)
    u_ref_b = u_ref_b.expand(B, CONTROL_DIM) if u_ref_b.shape == (CONTROL_DIM,) else u_ref_b
    if u_ref_b.shape != (B, CONTROL_DIM):
        raise ValueError(f"u_ref must be (2,) or (B, 2) with B = {B}, got {tuple(u_ref_b.shape)}")
    _check_finite("u_ref", u_ref_b)
    eps_t = torch.as_tensor(eps, dtype=dtype, device=device)
    if eps_t.ndim == 1:
        eps_t = eps_t.repeat_interleave(cfg.num_samples) if eps_t.shape == (B,) else eps_t

    N = cfg.num_samples
    states, redrawn = sample_states(mean_b, log_var_b, N, cfg, generator, params)  # (B, N, 3)

    # One flat batch of B*N QPs: v, delta, attention and u_ref repeat over the samples.
    rep = lambda t: t.repeat_interleave(N, dim=0)  # noqa: E731
    flat = states.reshape(B * N, 3)
    x = torch.zeros(B * N, STATE_DIM, dtype=dtype, device=device)
    x[:, D], x[:, MU], x[:, V_IDX], x[:, DELTA] = flat[:, SD], flat[:, SMU], rep(v_b), rep(delta_b)
    # The singularity margin was enforced by sample_states and attention checked on the B
    # values above, so the B*N-sized re-check inside lane_keeping_clf is skipped.
    terms = lane_keeping_clf(x, flat[:, SKAPPA], rep(k1_b), rep(k2_b), rep(c1_b), params, check=False)
    Q, p, G, h = clf_qp_matrices(terms, rep(u_ref_b), eps_t, params, H, slack_weight)
    controls = solve_qp(Q, p, G, h)[:, :CONTROL_DIM].reshape(B, N, CONTROL_DIM)

    out = most_likely_control(controls, cfg, prior, params)
    result = PropagationResult(control_samples=controls, state_samples=states, num_resampled=redrawn, **out)
    if unbatched:
        for name in ("u", "control_samples", "state_samples", "density", "probes", "log_posterior",
                     "kernel_cov", "kde_rank", "index"):
            setattr(result, name, getattr(result, name)[0])
    return result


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
        values = {}
        for name in self.FIELDS:
            value = overrides[name] if name in overrides else getattr(heads, name, None)
            if value is None:
                raise ValueError(f"uncertainty propagation needs head output {name!r}, which is missing or None")
            t = torch.as_tensor(value).to(self.dtype)
            values[name] = t.reshape(-1, CONTROL_DIM) if name == "u_ref" else t.reshape(-1)
        B = values["u_ref"].shape[0]
        for name, t in values.items():
            if t.shape[0] != B and t.numel() != 1:
                raise ValueError(f"head output {name!r} has {t.shape[0]} frames, u_ref has {B}")
        mean = torch.stack([values[n].expand(B) for n in ("d_mean", "mu_mean", "kappa_mean")], dim=-1)
        log_var = torch.stack([values[n].expand(B) for n in ("d_logvar", "mu_logvar", "kappa_logvar")], dim=-1)
        c = self.clf
        self.last = propagate(mean, log_var, values["v"].expand(B), values["delta"].expand(B), values["k1"].expand(B),
                              values["k2"].expand(B), values["c1"].expand(B), values["u_ref"], self.cfg,
                              self.generator, prior=self.prior, eps=c.eps, H=(c.H_a, c.H_omega),
                              slack_weight=c.slack_weight, params=self.params)
        return self.last

    def control(self, heads: Any, **overrides: Any) -> Tensor:
        """``u (..., 2)`` over the heads' leading dimensions, in the dtype of ``heads.d_mean``;
        the full result stays in :attr:`last` (for plotting)."""
        ref = overrides.get("d_mean", getattr(heads, "d_mean", None))
        u = self(heads, **overrides).u
        if isinstance(ref, Tensor):
            return u.to(ref.dtype).reshape(*ref.shape, CONTROL_DIM)
        return u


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
