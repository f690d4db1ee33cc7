"""The car's footprint in the obstacle barrier: how an obstacle's half-extents are grown, and
the barrier's shape (:mod:`attclf.clf.barrier`'s docstring has the geometry and why).

:func:`inflate` grows obstacle truths ``(s_o, d_o, half_length, half_width)`` [m] by the car's
half-size and the margin and scales them so the superellipse of power ``p`` passes through the
grown rectangle's corners (``k_s^-p + k_d^-p = 1``). A heading-aware :class:`Footprint` leaves the
car's half-width out of the lateral half-extent; :attr:`Footprint.shape` hands the turned car to
the barrier, which grows ``a_d(mu)`` with the turned car's bounding box.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

ArrayT = TypeVar("ArrayT", np.ndarray, Tensor)

__all__ = ["OBSTACLE_DIM", "POWER", "BarrierShape", "Footprint", "barrier_footprint", "inflate", "inflate_one"]

# An obstacle row: (s_o [m], d_o [m], a_s [m], a_d [m]): centre and half-extents, margins included.
OBSTACLE_DIM = 4
# The superellipse's default power (attclf.clf.barrier): even, so b is smooth and symmetric.
POWER = 8


@dataclass(frozen=True)
class BarrierShape:
    """What the barrier needs beyond the inflated obstacles ``(s_o, d_o, a_s, a_d)``: the
    superellipse's power and, heading-aware, the turned car's share of ``a_d`` (already scaled
    like ``a_d``): ``a_d(mu) = a_d + half_width cos mu + half_length sigma(mu)``,
    ``sigma = sqrt(sin^2 mu + eps^2)`` (:mod:`attclf.clf.barrier`).

    Attributes:
        power: the superellipse's power ``p``, even.
        half_length, half_width: the car's scaled half-size in ``a_d(mu)`` [m]; unused when
            road-aligned.
        eps: smoothing of ``|sin mu|`` [rad] (at ``mu = 0`` the box is ``half_length eps``
            wider); None: road-aligned, ``a_d`` constant.
    """

    power: int = POWER
    half_length: float = 0.0
    half_width: float = 0.0
    eps: float | None = None


@dataclass(frozen=True)
class Footprint:
    """The car's footprint, the clearance every obstacle constraint keeps, and the barrier's shape.

    Attributes:
        half_length: half the car's length [m].
        half_width: half the car's width [m].
        margin: clearance kept beyond touching [m].
        heading_eps: None: the footprint is road-aligned (the car's half-size added to the
            obstacle's); a smoothing [rad] > 0: heading-aware, the lateral half-extent grows with
            the turned car's bounding box, ``a_d(mu)`` (:mod:`attclf.clf.barrier`).
        power: the superellipse's even power ``p``.
        stretch: ``k_s`` > 1, the scale of the half-length (``k_d`` follows from
            ``k_s^-p + k_d^-p = 1``); None: ``k_s = k_d = 2^(1/p)``.
    """

    half_length: float = 2.3
    half_width: float = 0.9
    margin: float = 0.3
    heading_eps: float | None = None
    power: int = POWER
    stretch: float | None = None

    def __post_init__(self) -> None:
        for name in ("half_length", "half_width", "margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Footprint.{name} must be finite and >= 0, got {value!r}")
        if self.heading_eps is not None and not (math.isfinite(self.heading_eps) and self.heading_eps > 0):
            raise ValueError(f"Footprint.heading_eps must be None or positive and finite, got {self.heading_eps!r}")
        if not (isinstance(self.power, int) and self.power >= 2 and self.power % 2 == 0):
            raise ValueError(f"Footprint.power must be an even int >= 2, got {self.power!r}")
        if self.stretch is not None and not (math.isfinite(self.stretch) and self.stretch > 1):
            raise ValueError(f"Footprint.stretch must be None or finite and > 1, got {self.stretch!r}")

    @cached_property
    def growth(self) -> tuple[float, float]:
        """What :func:`inflate` adds to an obstacle's half-length and half-width [m]: the car's
        half-size and the margin; heading-aware, the turned car's longest reach along the road,
        ``hypot(half_length, half_width)``, and no half-width (the barrier turns the car itself)."""
        if self.heading_eps is not None:
            return math.hypot(self.half_length, self.half_width) + self.margin, self.margin
        return self.half_length + self.margin, self.half_width + self.margin

    @cached_property
    def scales(self) -> tuple[float, float]:
        """``(k_s, k_d)``: the grown half-extents' scales that put the superellipse through the
        rectangle's corners, ``k_s^-p + k_d^-p = 1`` (module docstring)."""
        p = self.power
        if self.stretch is None:
            return 2.0 ** (1.0 / p), 2.0 ** (1.0 / p)
        return self.stretch, (1 - self.stretch ** -p) ** (-1.0 / p)

    @cached_property
    def shape(self) -> BarrierShape:
        """The barrier's power and, heading-aware, the turned car's share of ``a_d``
        (road-aligned, :func:`inflate` adds the car's half-size to every obstacle instead)."""
        if self.heading_eps is None:
            return BarrierShape(self.power)
        k_d = self.scales[1]
        return BarrierShape(self.power, self.half_length * k_d, self.half_width * k_d, self.heading_eps)


def barrier_footprint() -> Footprint:
    """The barrier's default footprint, shared by the classical CBF-CLF-QP and the learned barrier
    layer: heading-aware (``a_d`` grows with the turned car, smoothed by 0.2 rad), an ellipse
    stretched 2.5 times along the road (the lateral scale is then 1.09) and a 0.1 m margin
    (docs/obstacles.md has the choice)."""
    return Footprint(margin=0.1, heading_eps=0.2, power=2, stretch=2.5)


def inflate(truths: ArrayT, footprint: Footprint) -> ArrayT:
    """Obstacle truths ``(..., K, 4)`` = ``(s_o, d_o, half_length, half_width)`` [m] (NumPy or
    torch) -> the barrier's ``(s_o, d_o, a_s, a_d)``: half-extents grown by the margin and, for
    a road-aligned footprint, the car's half-size (a heading-aware one passes the car to the
    barrier in :attr:`Footprint.shape`), then scaled by :attr:`Footprint.scales` so the
    superellipse contains that rectangle."""
    grow = np.array([0.0, 0.0, *footprint.growth])
    gain = np.array([1.0, 1.0, *footprint.scales])
    if isinstance(truths, Tensor):
        g, k = (torch.as_tensor(a, dtype=truths.dtype, device=truths.device) for a in (grow, gain))
        return (truths + g) * k
    return (truths + grow) * gain


def inflate_one(truths: Sequence[Sequence[float]], footprint: Footprint) -> list[tuple[float, float, float, float]]:
    """:func:`inflate` of one frame's ``K`` truths ``(s_o, d_o, half_length, half_width)`` [m] on
    Python floats, the same arithmetic: one ``(s_o, d_o, a_s, a_d)`` per obstacle."""
    grow_s, grow_d = footprint.growth
    k_s, k_d = footprint.scales
    return [(s_o, d_o, (half_length + grow_s) * k_s, (half_width + grow_d) * k_d)
            for s_o, d_o, half_length, half_width in truths]
