"""Obstacle barriers: a high-order control barrier function (HOCBF) per obstacle, in closed form.

An obstacle sits at ``(s_o, d_o)`` in the road's curvilinear frame with half-extents
``(a_s, a_d)`` that already include the car's own half-size and a margin (:func:`inflate`). Its
barrier is the superellipse norm of even power ``p = POWER`` minus one

    b(x) = ( ((s - s_o) / a_s)^p + ((d - d_o) / a_d)^p )^(1/p) - 1     (b >= 0: outside the obstacle)

The norm (not its ``p``-th power) grows like a distance, so ``b' / b`` stays of the order of
``v / distance`` far away and the class-K gains keep one meaning at every range; its ``p``-th
power would decay like ``distance^8`` and need gains of ``8 v / distance``.

An ellipse (``p = 2``) through the half-extents misses the corners of the rectangle the car's
centre must avoid (the obstacle grown by the car's footprint): a car passing diagonally would
touch it with ``b > 0``. :func:`inflate` therefore scales the half-extents by ``2^(1/p)``, so
the superellipse passes through the rectangle's corners and contains it; ``p = 8`` keeps that
scale at 1.09 (an ellipse would need 1.41, wider than the free part of a lane).

``s`` and ``d`` are moved by the controls only through ``v`` and ``delta`` (eq. 12), so ``b`` has
relative degree 2 for both ``u_a`` and ``u_omega``: ``L_g b = 0`` and the control first shows in
``b''``. With linear class-K functions ``alpha_1(b) = p1 b`` and ``alpha_2(psi) = p2 psi`` the
HOCBF of Xiao & Belta (2019) is

    psi_0 = b,   psi_1 = b' + p1 b,   psi_2 = psi_1' + p2 psi_1 >= 0
    <=>  L_f^2 b + L_g L_f b u + (p1 + p2) L_f b + p1 p2 b >= 0            (one QP row, hard)

and any control that meets it keeps ``{b >= 0} & {psi_1 >= 0}`` forward invariant (Theorem 4
there) under these assumptions, which every user of the row should know:

* the state is observed exactly, and ``kappa`` and the obstacle are held constant between control
  steps (the paper's piecewise-constant observation, as for the CLF row, eq. 9); with a sampled
  control the invariance holds up to the step's discretisation error;
* the actuator box ``|u_a| <= u_a_max``, ``|u_omega| <= u_omega_max`` sits in the same QP, so the
  row can be *infeasible*: close to an obstacle at speed no admissible control satisfies it.
  That is reported, never papered over (:class:`attclf.control.cbf_clf_qp.CBFCLFQPController`
  counts it per frame);
* the steering stop ``|delta| <= delta_max`` and ``v >= v_min`` of the plant are not in the QP: a
  control that drives the wheel into its stop is not applied as commanded;
* the car is a rectangle aligned with the road; turned by ``mu`` it reaches further by about
  ``half_length * |sin(mu)|``, which the margin must cover (0.3 m: ``|mu| <~ 0.13 rad``);
* the barrier is symmetric about ``d = d_o``: a car aimed exactly at an obstacle's centre line
  has ``db/dd = 0`` there and can only brake. Real obstacles sit off the lane centre, and the CLF
  pulls the car back to it, so the barrier's gradient picks a side.

The gains ``p1, p2`` [1/s] may come from a network (BarrierNet, Xiao et al. 2021), as the
attention ``k1, k2, c1`` does for the CLF: every term here is differentiable in them.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from attclf.dynamics import MATH_OPS, TORCH_OPS, VehicleParams, slip_angle
from attclf.state import DELTA, MU, STATE_DIM, D, S, V

ArrayT = TypeVar("ArrayT", np.ndarray, Tensor)

__all__ = ["OBSTACLE_DIM", "POWER", "BarrierTerms", "Footprint", "barrier_terms_one", "hocbf_constraint",
           "hocbf_rows_one", "inflate", "inflate_one", "obstacle_barrier", "obstacle_barrier_terms", "psi1"]

# An obstacle row: (s_o [m], d_o [m], a_s [m], a_d [m]): centre and half-extents, margins included.
OBSTACLE_DIM = 4
# The superellipse's power (module docstring): even, so b is smooth and symmetric.
POWER = 8


@dataclass(frozen=True)
class Footprint:
    """The car's footprint and the clearance every obstacle constraint keeps.

    Attributes:
        half_length: half the car's length [m].
        half_width: half the car's width [m].
        margin: clearance kept beyond touching [m].
    """

    half_length: float = 2.3
    half_width: float = 0.9
    margin: float = 0.3

    def __post_init__(self) -> None:
        for name in ("half_length", "half_width", "margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Footprint.{name} must be finite and >= 0, got {value!r}")


def inflate(truths: ArrayT, footprint: Footprint) -> ArrayT:
    """Obstacle truths ``(..., K, 4)`` = ``(s_o, d_o, half_length, half_width)`` [m] (NumPy or
    torch) -> the barrier's ``(s_o, d_o, a_s, a_d)``: half-extents grown by the car's half-size
    and the margin, then scaled by ``2^(1/POWER)`` so the superellipse contains that rectangle."""
    scale = 2.0 ** (1.0 / POWER)
    grow = np.array([0.0, 0.0, footprint.half_length + footprint.margin, footprint.half_width + footprint.margin])
    gain = np.array([1.0, 1.0, scale, scale])
    if isinstance(truths, Tensor):
        g, k = (torch.as_tensor(a, dtype=truths.dtype, device=truths.device) for a in (grow, gain))
        return (truths + g) * k
    return (truths + grow) * gain


def inflate_one(truths: Sequence[Sequence[float]], footprint: Footprint) -> list[tuple[float, float, float, float]]:
    """:func:`inflate` of one frame's ``K`` truths ``(s_o, d_o, half_length, half_width)`` [m] on
    Python floats, the same arithmetic: one ``(s_o, d_o, a_s, a_d)`` per obstacle."""
    scale = 2.0 ** (1.0 / POWER)
    grow_s, grow_d = footprint.half_length + footprint.margin, footprint.half_width + footprint.margin
    return [(s_o, d_o, (half_length + grow_s) * scale, (half_width + grow_d) * scale)
            for s_o, d_o, half_length, half_width in truths]


@dataclass
class BarrierTerms:
    """A barrier and its Lie derivatives at a batch of states, one column per obstacle.

    Attributes:
        b: ``(..., K)``, the barrier value (>= 0 outside the obstacle).
        Lfb: ``(..., K)``, ``b'`` (``L_g b = 0``: relative degree 2).
        Lf2b: ``(..., K)``, ``L_f^2 b``.
        LgLfb: ``(..., K, 2)``, ``L_g L_f b`` for ``u = (u_a, u_omega)``.
    """

    b: Tensor
    Lfb: Tensor
    Lf2b: Tensor
    LgLfb: Tensor

    def __iter__(self) -> Iterator[Tensor]:
        return iter((self.b, self.Lfb, self.Lf2b, self.LgLfb))


def _check_obstacles(x: Tensor, obstacles: Tensor) -> None:
    if x.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"state x must have shape (..., {STATE_DIM}), got {tuple(x.shape)}")
    if obstacles.ndim < 1 or obstacles.shape[-1:] != (OBSTACLE_DIM,):
        raise ValueError(f"obstacles must have shape (..., K, {OBSTACLE_DIM}) = (s_o, d_o, a_s, a_d), "
                         f"got {tuple(obstacles.shape)}")
    if not torch.isfinite(obstacles).all():
        raise ValueError("obstacles have non-finite entries")
    if (obstacles[..., 2:] <= 0).any():
        raise ValueError(f"obstacle half-extents a_s, a_d must be positive, got min {float(obstacles[..., 2:].min()):.4g}")


def obstacle_barrier(x: Tensor, obstacles: Tensor) -> Tensor:
    """``b(x)`` of the module docstring, ``(..., K)``.

    Args:
        x: state ``(..., 5)`` = ``(s, d, mu, v, delta)``.
        obstacles: ``(..., K, 4)`` = ``(s_o, d_o, a_s, a_d)`` [m], broadcast against ``x``.
    """
    _check_obstacles(x, obstacles)
    rs = (x[..., S].unsqueeze(-1) - obstacles[..., 0]) / obstacles[..., 2]
    rd = (x[..., D].unsqueeze(-1) - obstacles[..., 1]) / obstacles[..., 3]
    return torch.linalg.vector_norm(torch.stack((rs, rd), dim=-1), ord=POWER, dim=-1) - 1


def obstacle_barrier_terms(x: Tensor, kappa: Tensor | float, obstacles: Tensor,
                           params: VehicleParams = VehicleParams(), check: bool = True) -> BarrierTerms:
    """``b``, ``L_f b``, ``L_f^2 b`` and ``L_g L_f b`` of every obstacle, in closed form.

    With ``theta = mu + beta``, ``D = 1 - d kappa`` and eq. 12 (``kappa`` constant):
    ``s' = v cos(theta) / D``, ``d' = v sin(theta)``, ``mu'_f = v sin(beta) / l_r - kappa s'``,
    ``theta' = mu' + beta'(delta) u_omega``, ``v' = u_a``, so

        d'' = v cos(theta) mu' + sin(theta) u_a + v cos(theta) beta' u_omega
        s'' = (-v sin(theta) mu' + v cos(theta) kappa d' / D) / D
              + cos(theta) / D u_a - v sin(theta) beta' / D u_omega

    With ``r_s = (s - s_o) / a_s``, ``r_d`` likewise, ``N = |(r_s, r_d)|_p = b + 1`` and
    ``t = r / N`` (``|t| <= 1``, so no power overflows):
    ``b_s = t_s^(p-1) / a_s``, ``b_ss = (p-1) t_s^(p-2) (1 - t_s^p) / (N a_s^2)``,
    ``b_sd = -(p-1) t_s^(p-1) t_d^(p-1) / (N a_s a_d)`` (and ``b_d``, ``b_dd`` likewise), then
    ``b' = b_s s' + b_d d'`` and ``b'' = b_ss s'^2 + 2 b_sd s' d' + b_dd d'^2 + b_s s'' + b_d d''``.

    Args:
        x: state ``(..., 5)``.
        kappa: road curvature at ``s`` ``(...)`` [1/m].
        obstacles: ``(..., K, 4)`` = ``(s_o, d_o, a_s, a_d)`` [m].
        params: vehicle geometry.
        check: validate the inputs and the curvilinear singularity.

    Returns:
        :class:`BarrierTerms`; differentiable w.r.t. ``x``, ``kappa`` and ``obstacles``.
    """
    kappa = torch.as_tensor(kappa, dtype=x.dtype, device=x.device)
    if check:
        _check_obstacles(x, obstacles)
        if float((1 - x[..., D] * kappa).min()) < params.singularity_margin:
            raise ValueError("1 - d*kappa is below the singularity margin")
    s, d, mu, v, delta = (x[..., i].unsqueeze(-1) for i in (S, D, MU, V, DELTA))
    motion = _motion(d, mu, v, delta, kappa.unsqueeze(-1), params, TORCH_OPS)
    a_s, a_d = obstacles[..., 2], obstacles[..., 3]
    rs, rd = (s - obstacles[..., 0]) / a_s, (d - obstacles[..., 1]) / a_d  # scaled offsets (..., K)
    # The car's centre at an obstacle's centre has no barrier gradient; the floor keeps it finite.
    N = torch.linalg.vector_norm(torch.stack((rs, rd), dim=-1), ord=POWER, dim=-1).clamp(min=1e-9)
    Lfb, Lf2b, LgLfb_a, LgLfb_w = _lie(rs / N, rd / N, N, a_s, a_d, motion)
    return BarrierTerms(N - 1, Lfb, Lf2b, torch.stack((LgLfb_a, LgLfb_w), dim=-1))


def _motion(d, mu, v, delta, kappa, params: VehicleParams, ops) -> tuple:
    """What the barrier's Lie derivatives need of the plant (eq. 12), written once over ``ops``
    (tensors or floats): ``s'``, ``d'``, the drift of ``s''`` and ``d''``, and their
    derivatives by ``(u_a, u_omega)``."""
    a = params.l_r / params.wheelbase
    beta = slip_angle(delta, params, ops)
    tan_d = ops.tan(delta)
    dbeta = a / ops.cos(delta) ** 2 / (1 + (a * tan_d) ** 2)
    sin_t, cos_t = ops.sin(mu + beta), ops.cos(mu + beta)
    inv_D = 1 / (1 - d * kappa)
    s_dot = v * cos_t * inv_D
    d_dot = v * sin_t
    mu_dot = v * ops.sin(beta) / params.l_r - kappa * s_dot
    d_dd0 = v * cos_t * mu_dot
    s_dd0 = (-v * sin_t * mu_dot + v * cos_t * kappa * d_dot * inv_D) * inv_D
    # d(s'', d'') / d(u_a, u_omega)
    ds_ua, ds_uw = cos_t * inv_D, -v * sin_t * dbeta * inv_D
    dd_ua, dd_uw = sin_t, v * cos_t * dbeta
    return s_dot, d_dot, s_dd0, d_dd0, ds_ua, ds_uw, dd_ua, dd_uw


def _lie(ts, td, N, a_s, a_d, motion: tuple) -> tuple:
    """``(L_f b, L_f^2 b, (L_g L_f b)_a, (L_g L_f b)_omega)`` of the superellipse norm ``N`` at
    the normalised offsets ``ts = rs / N``, ``td = rd / N`` (tensors or floats)."""
    s_dot, d_dot, s_dd0, d_dd0, ds_ua, ds_uw, dd_ua, dd_uw = motion
    n = POWER
    b_s, b_d = ts ** (n - 1) / a_s, td ** (n - 1) / a_d
    b_ss = (n - 1) * ts ** (n - 2) * (1 - ts**n) / (N * a_s**2)
    b_dd = (n - 1) * td ** (n - 2) * (1 - td**n) / (N * a_d**2)
    b_sd = -(n - 1) * (ts * td) ** (n - 1) / (N * a_s * a_d)
    Lfb = b_s * s_dot + b_d * d_dot
    Lf2b = b_ss * s_dot**2 + 2 * b_sd * s_dot * d_dot + b_dd * d_dot**2 + b_s * s_dd0 + b_d * d_dd0
    return Lfb, Lf2b, b_s * ds_ua + b_d * dd_ua, b_s * ds_uw + b_d * dd_uw


def barrier_terms_one(x: Sequence[float], kappa: float, obstacles: Sequence[Sequence[float]],
                      params: VehicleParams = VehicleParams()) -> list[tuple[float, float, float, float, float]]:
    """:func:`obstacle_barrier_terms` of one frame on Python floats (a control step, where each
    torch call would cost more than its arithmetic): the same closed form, term for term.

    No checks: the caller validates what :func:`obstacle_barrier_terms` checks (finite inputs,
    positive half-extents, ``1 - d kappa`` above the singularity margin).

    Args:
        x: ``(s, d, mu, v, delta)`` [m, m, rad, m/s, rad], five floats.
        kappa: curvature at ``s`` [1/m].
        obstacles: ``K`` rows ``(s_o, d_o, a_s, a_d)`` [m] (inflated, :func:`inflate`).
        params: vehicle geometry.

    Returns:
        One ``(b, L_f b, L_f^2 b, (L_g L_f b)_a, (L_g L_f b)_omega)`` per obstacle.
    """
    s, d, mu, v, delta = x
    motion = _motion(d, mu, v, delta, kappa, params, MATH_OPS)
    n, out = POWER, []
    for s_o, d_o, a_s, a_d in obstacles:
        rs, rd = (s - s_o) / a_s, (d - d_o) / a_d
        # the norm scaled by the larger offset: a Python float power raises on overflow, where
        # torch's would give inf
        big = max(abs(rs), abs(rd))
        N = max(big * ((rs / big) ** n + (rd / big) ** n) ** (1 / n) if big > 0 else 0.0, 1e-9)
        Lfb, Lf2b, LgLfb_a, LgLfb_w = _lie(rs / N, rd / N, N, a_s, a_d, motion)
        out.append((N - 1, Lfb, Lf2b, LgLfb_a, LgLfb_w))
    return out


def hocbf_constraint(terms: BarrierTerms, p1: Tensor | float, p2: Tensor | float) -> tuple[Tensor, Tensor]:
    """The HOCBF condition ``psi_2 >= 0`` of every obstacle as QP rows ``G u <= h``.

    Args:
        terms: :class:`BarrierTerms` with ``K`` obstacles.
        p1, p2: class-K gains [1/s], positive, float or broadcastable to ``(..., K)``.

    Returns:
        ``G (..., K, 2) = -L_g L_f b`` and ``h (..., K) = L_f^2 b + (p1 + p2) L_f b + p1 p2 b``.
    """
    b, Lfb, Lf2b, LgLfb = terms
    p1 = torch.as_tensor(p1, dtype=b.dtype, device=b.device)
    p2 = torch.as_tensor(p2, dtype=b.dtype, device=b.device)
    if not (torch.isfinite(p1).all() and torch.isfinite(p2).all()) or (p1 <= 0).any() or (p2 <= 0).any():
        raise ValueError("HOCBF gains p1, p2 must be positive and finite")
    return -LgLfb, Lf2b + (p1 + p2) * Lfb + p1 * p2 * b


def hocbf_rows_one(terms: Sequence[tuple[float, float, float, float, float]], p1: float,
                   p2: float) -> list[tuple[float, float, float]]:
    """:func:`hocbf_constraint` on the floats of :func:`barrier_terms_one`, the same arithmetic:
    one row ``(G_a, G_omega, h)`` of ``G u <= h`` per obstacle. The gains are not checked
    (:class:`attclf.control.cbf_clf_qp.CBFConfig` has)."""
    return [(-g_a, -g_w, Lf2b + (p1 + p2) * Lfb + p1 * p2 * b) for b, Lfb, Lf2b, g_a, g_w in terms]


def psi1(terms: BarrierTerms, p1: Tensor | float) -> Tensor:
    """``psi_1 = b' + p1 b`` ``(..., K)``: the second set whose invariance the HOCBF keeps."""
    return terms.Lfb + torch.as_tensor(p1, dtype=terms.b.dtype, device=terms.b.device) * terms.b
