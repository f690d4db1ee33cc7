"""The errors of :mod:`attclf.qp`; each names the offending batch indices."""

from __future__ import annotations

from attclf.errors import UserError


class QPError(ValueError):
    """Base class of the solver's errors; ``indices`` are the offending batch indices."""

    def __init__(self, message: str, indices: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.indices = tuple(indices)


class QPInputError(QPError, UserError):
    """Mis-shaped, non-finite or otherwise invalid inputs (e.g. Q not positive definite)."""


class InfeasibleQPError(QPError, UserError):
    """No z satisfies ``G z <= h`` (confirmed by a linear program)."""


class QPSolverError(QPError):
    """The problem is feasible but no candidate active set passed the KKT check."""


class UnboundedQPError(QPError, UserError):
    """The objective decreases without bound on the feasible set (Q singular along a feasible
    direction of descent)."""
