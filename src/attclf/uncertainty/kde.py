"""Gaussian kernel density estimation with Scott's bandwidth (eq. 10), as ``scipy.stats.gaussian_kde``.

The public :func:`scott_kernel_covariance` and :func:`kde_log_density` are torch functions;
the ``_np_*`` internals are their NumPy versions for the propagation step (tiny arrays, where
NumPy is several times cheaper than torch), with closed-form 2x2 Cholesky factors and
eigenvalues. Degenerate sample sets (all equal, or a covariance singular in one direction)
are handled by a rank decision in bound-normalized units and a KDE on the support
(:func:`_degenerate_log_density`; screened by :func:`_regular`), not by jitter.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.distance import cdist
from torch import Tensor

# Eigenvalue ratio below which a sample covariance is singular (std ratio 1e-6).
_COND_TOL = 1e-12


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


# NumPy versions for the propagation step: the arrays are tiny (N <= a few hundred samples,
# k <= 2), where a NumPy op costs ~1 us against ~5-10 us for torch; a control step is batch 1
# and never needs gradients.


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
        a0, b0, d0 = float(c[0, 0, 0]), float(c[0, 0, 1]), float(c[0, 1, 1])
        m0, r0 = 0.5 * (a0 + d0), math.hypot(0.5 * (a0 - d0), b0)
        return np.array([[m0 - r0, m0 + r0]])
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
