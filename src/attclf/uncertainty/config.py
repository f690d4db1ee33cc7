"""Configuration and result types of uncertainty propagation (Sec. 4.2).

:class:`UncertaintyConfig` (sample count, KDE dimensions, probes, grid, singularity handling,
degeneracy tolerance, seed), :class:`PropagationResult` (what :func:`~attclf.uncertainty.propagate`
returns), the :data:`Prior` type (an unnormalized density over controls), and the indices
``SD, SMU, SKAPPA`` of ``(d, mu, kappa)`` in a sampled state vector.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from torch import Tensor

from attclf.state import ESTIMATE, U_A, U_OMEGA

# Index of d, mu, kappa in a sampled state vector (N, 3), which is in the ESTIMATE layout.
SD, SMU, SKAPPA = (ESTIMATE.index(name) for name in ("d", "mu", "kappa"))

Prior = Callable[[Tensor], Tensor]
"""An unnormalized density over controls: ``u (P, 2) -> (P,)``, non-negative, pointwise."""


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
