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

from dataclasses import dataclass

__all__ = [
    "ATTENTION", "CONTROL", "CONTROL_DIM", "D", "DATASET", "DELTA", "ESTIMATE", "KAPPA", "Layout", "MU", "OBSERVED",
    "PLANT", "S", "SENSORS", "STATE_DIM", "U_A", "U_OMEGA", "V",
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

    def take(self, other: "Layout | tuple[str, ...]") -> list[int]:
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
