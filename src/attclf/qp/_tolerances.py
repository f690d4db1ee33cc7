"""The solver's tolerances, one frozen dataclass passed to every path."""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass, fields

# Beyond this many candidate active sets the enumeration is the wrong method.
MAX_CANDIDATES = 20_000


@dataclass(frozen=True)
class QPTolerances:
    """Tolerances of :func:`attclf.qp.solve_qp`, all relative (rows are scaled to unit
    ``Q^{-1}``-norm, so ``diag(G Q^{-1} G') = 1``).

    Attributes:
        pivot: a Schur complement of the normalised ``M = G Q^{-1} G'`` below this means the
            rows of the candidate active set are linearly dependent (angle between a row and
            the span of the others below ~1e-6 rad in the ``Q^{-1}`` metric).
        q_pivot: Q is not positive definite if an elimination pivot is below this times
            ``|Q_jj|``.
        tie: candidate violations below this count as exact, so the smallest active set wins
            a tie.
        accept: the best candidate's violation must be below this, else the problem failed.
        residual: the largest relative KKT residual a solution may have (primal feasibility,
            stationarity, dual feasibility, complementarity, each scaled by the data as in
            :func:`attclf.qp._checks.kkt_residual`), else the problem is not solved.
        infeasible_margin: infeasibility is confirmed when no point violates every
            (normalised) row by less than this.
        ipm: the interior-point method stops when its residuals and duality measure are below
            this (relative); its polished solution is then checked against ``residual``.
    """

    pivot: float = 1e-12
    q_pivot: float = 1e-12
    tie: float = 1e-10
    accept: float = 1e-8
    residual: float = 1e-8
    infeasible_margin: float = 1e-9
    ipm: float = 1e-12

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"QPTolerances.{f.name} must be a finite number >= 0, got {value!r}")

    def kernel_args(self) -> tuple[float, float, float, float, float]:
        """``(pivot, q_pivot, tie, accept, residual)``, the order of :func:`attclf.qp._kernel.forward`."""
        return astuple(self)[:5]


DEFAULT_TOLERANCES = QPTolerances()
