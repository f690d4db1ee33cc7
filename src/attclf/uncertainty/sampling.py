"""State samples ``(d, mu, kappa)`` from the heads' independent Gaussians (step 1 of Sec. 4.2).

Draws come from ``torch.randn(generator)``; samples past the singularity margin
``1 - d*kappa`` are redrawn (a truncated Gaussian) or raise, and a mean past it always
raises. Also the NumPy conversion and finiteness checks the propagation step shares.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from attclf.dynamics import CurvilinearSingularityError, VehicleParams
from attclf.uncertainty.config import SD, SKAPPA, UncertaintyConfig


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
