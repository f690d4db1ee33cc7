"""Every state layout of attclf and its named indices, in one place.

==================  ===================================  ==============================================
layout              order                                used by
==================  ===================================  ==============================================
:data:`PLANT`       ``(s, d, mu, v, delta)``             the car model (eq. 12), controllers, ``info["x"]``
:data:`CONTROL`     ``(u_a, u_omega)``                   every controller and the QP's first two variables
:data:`OBSERVED`    ``(d, mu, v, delta, kappa)``         the env observation's ``"state"``, att-CLF (state) input
:data:`DATASET`     ``(s, d, mu, v, delta, kappa)``      the dataset's ``state`` columns (docs/dataset_schema.md)
:data:`ESTIMATE`    ``(d, mu, kappa)``                   the Gaussian estimate heads, uncertainty propagation
:data:`SENSORS`     ``(v, delta)``                       the car's own sensors fed to every image policy
:data:`ATTENTION`   ``(k1, k2, c1)``                     the stability attention of the att-CLF (Sec. 4.1)
==================  ===================================  ==============================================

Units: ``s, d`` [m], ``mu, delta`` [rad], ``v`` [m/s], ``kappa`` [1/m], ``u_a`` [m/s^2],
``u_omega`` [rad/s], ``k1, k2`` [s], ``c1`` [-].

Select one layout's fields out of another by name, never by a literal slice:
``states[..., DATASET.take(ESTIMATE)]`` is ``(d, mu, kappa)`` of dataset rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ATTENTION",
    "CONTROL",
    "CONTROL_DIM",
    "DATASET",
    "DELTA",
    "ESTIMATE",
    "KAPPA",
    "MU",
    "OBSERVED",
    "PLANT",
    "SENSORS",
    "STATE_DIM",
    "U_A",
    "U_OMEGA",
    "D",
    "InitialStateConfig",
    "Layout",
    "S",
    "V",
]


@dataclass(frozen=True)
class Layout:
    """An ordered tuple of named fields.

    Attributes:
        names: the field names, in vector order.
    """

    names: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(set(self.names)) != len(self.names) or not self.names:
            raise ValueError(f"a layout needs distinct field names, got {self.names}")

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of field ``name``; a ``KeyError`` naming the layout if it has no such field."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"layout {self.names} has no field {name!r}") from None

    def take(self, other: Layout | tuple[str, ...]) -> list[int]:
        """Positions in this layout of ``other``'s fields, in ``other``'s order (an index list
        for ``array[..., idx]``)."""
        names = other.names if isinstance(other, Layout) else tuple(other)
        return [self.index(n) for n in names]


PLANT = Layout(("s", "d", "mu", "v", "delta"))
CONTROL = Layout(("u_a", "u_omega"))
OBSERVED = Layout(("d", "mu", "v", "delta", "kappa"))
DATASET = Layout(("s", "d", "mu", "v", "delta", "kappa"))
ESTIMATE = Layout(("d", "mu", "kappa"))
SENSORS = Layout(("v", "delta"))
ATTENTION = Layout(("k1", "k2", "c1"))

# Named indices of the plant state x and the control u (the paper's order, eq. 12).
S, D, MU, V, DELTA = range(len(PLANT))
U_A, U_OMEGA = range(len(CONTROL))
STATE_DIM = len(PLANT)
CONTROL_DIM = len(CONTROL)
# The curvature column of a dataset state row (the plant state plus kappa at s).
KAPPA = DATASET.index("kappa")


@dataclass(frozen=True)
class InitialStateConfig:
    """The distribution of an episode's initial plant state ``x0 = (s, d, mu, v, delta)``:
    independent uniforms, ``delta = 0``.

    Attributes:
        d0_max: lateral offset drawn in ``[-d0_max, d0_max]`` [m].
        mu0_max: heading error drawn in ``[-mu0_max, mu0_max]`` [rad].
        v0: mean speed [m/s].
        v0_jitter: speed drawn in ``v0 +- v0_jitter`` [m/s].
        s0_max: arc length drawn in ``[0, s0_max]`` [m].
    """

    d0_max: float = 1.5
    mu0_max: float = 0.3
    v0: float = 8.0
    v0_jitter: float = 0.5
    s0_max: float = 20.0

    def __post_init__(self) -> None:
        for name in ("d0_max", "mu0_max", "v0_jitter", "s0_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"InitialStateConfig.{name} must be finite and >= 0, got {value!r}")
        if not self.mu0_max < math.pi / 2:
            raise ValueError(f"InitialStateConfig.mu0_max must be below pi/2, got {self.mu0_max!r}")
        if not (math.isfinite(self.v0) and self.v0 - self.v0_jitter >= 0):
            raise ValueError(f"InitialStateConfig needs v0 - v0_jitter >= 0, got v0={self.v0!r}, "
                             f"v0_jitter={self.v0_jitter!r}")

    def check(self, lane_width: float, v_min: float, v_max: float, road_length: float) -> None:
        """Raise ``ValueError`` naming the field if the distribution leaves the lane
        ``|d| < lane_width / 2`` [m], the speed range ``[v_min, v_max]`` [m/s] or the road."""
        if not self.d0_max < 0.5 * lane_width:
            raise ValueError(f"d0_max must be in [0, {0.5 * lane_width}) (inside the lane), got {self.d0_max!r}")
        if not (v_min <= self.v0 - self.v0_jitter and self.v0 + self.v0_jitter <= v_max):
            raise ValueError(f"initial speed {self.v0!r} +- {self.v0_jitter!r} must lie in [{v_min}, {v_max}]")
        if not self.s0_max < road_length:
            raise ValueError(f"s0_max must be in [0, road length {road_length}), got {self.s0_max!r}")

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One ``x0 (5,)`` float64, drawing ``s, d, mu, v`` in that order from ``rng``."""
        return np.array([rng.uniform(0, self.s0_max), rng.uniform(-self.d0_max, self.d0_max),
                         rng.uniform(-self.mu0_max, self.mu0_max),
                         rng.uniform(self.v0 - self.v0_jitter, self.v0 + self.v0_jitter), 0.0])
