"""Curvilinear kinematic bicycle (Rucco et al. 2015), the paper's eq. 12.

State ``x = (s, d, mu, v, delta)``:

==========  =========  ==========================================================
symbol      unit       meaning
==========  =========  ==========================================================
``s``       m          arc length of the closest centerline point
``d``       m          lateral offset of the centre of gravity, positive to the left
``mu``      rad        heading error ``psi - phi`` against the centerline tangent
``v``       m/s        speed
``delta``   rad        steering angle
==========  =========  ==========================================================

Control ``u = (u_a, u_omega)``: acceleration [m/s^2] and steering rate [rad/s].
``kappa`` [1/m] is the road curvature at ``s`` (positive for a left turn).

The right-hand side is written once, in :func:`rhs`, over a small math namespace, so the
torch model here and the CasADi NMPC (:mod:`attclf.control.nmpc`) share the same equations.

Singularity: ``sdot`` divides by ``1 - d*kappa``, which vanishes when the car sits on the
centre of curvature. With ``check=True`` (the default) the torch functions raise
:class:`CurvilinearSingularityError` when ``1 - d*kappa < params.singularity_margin``;
they never return inf silently. CasADi cannot raise on symbols, so the NMPC adds the same
margin as a constraint instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import torch
from torch import Tensor

from attclf.state import CONTROL_DIM, DELTA, MU, STATE_DIM, U_A, U_OMEGA, D, S, V


class CurvilinearSingularityError(ValueError):
    """``1 - d*kappa`` is at or below the margin: the curvilinear frame is undefined."""


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and bounds of the car.

    Attributes:
        l_r: distance from the rear axle to the centre of gravity [m].
        l_f: distance from the front axle to the centre of gravity [m].
        u_a_max: acceleration bound, ``|u_a| <= u_a_max`` [m/s^2].
        u_omega_max: steering-rate bound, ``|u_omega| <= u_omega_max`` [rad/s].
        delta_max: steering-angle bound, ``|delta| <= delta_max`` [rad].
        v_min: lowest speed [m/s].
        v_max: highest speed [m/s].
        singularity_margin: smallest admissible ``1 - d*kappa`` [-].
    """

    l_r: float = 1.39
    l_f: float = 1.39
    u_a_max: float = 7.0
    u_omega_max: float = 1.0
    delta_max: float = 0.75
    v_min: float = 0.0
    v_max: float = 15.0
    singularity_margin: float = 0.05

    def __post_init__(self) -> None:
        for name in ("l_r", "l_f", "u_a_max", "u_omega_max", "delta_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"VehicleParams.{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.v_min) and math.isfinite(self.v_max) and self.v_min < self.v_max):
            raise ValueError(f"VehicleParams needs v_min < v_max, got v_min={self.v_min!r}, v_max={self.v_max!r}")
        if self.delta_max >= math.pi / 2:
            raise ValueError(f"VehicleParams.delta_max must be below pi/2, got {self.delta_max!r}")
        if not (0 < self.singularity_margin < 1):
            raise ValueError(f"VehicleParams.singularity_margin must be in (0, 1), got {self.singularity_margin!r}")

    @property
    def wheelbase(self) -> float:
        """``l_r + l_f`` [m]."""
        return self.l_r + self.l_f


TORCH_OPS = SimpleNamespace(sin=torch.sin, cos=torch.cos, tan=torch.tan, atan=torch.atan)
NUMPY_OPS = SimpleNamespace(sin=np.sin, cos=np.cos, tan=np.tan, atan=np.arctan)
# Python floats: a single control step, where even NumPy's per-call overhead dominates.
MATH_OPS = SimpleNamespace(sin=math.sin, cos=math.cos, tan=math.tan, atan=math.atan)


def slip_angle(delta, params: VehicleParams, ops=TORCH_OPS):
    """``beta = arctan(l_r / (l_r + l_f) * tan(delta))`` [rad], eq. 12."""
    return ops.atan(params.l_r / params.wheelbase * ops.tan(delta))


def rhs(s, d, mu, v, delta, u_a, u_omega, kappa, params: VehicleParams, ops=TORCH_OPS):
    """Eq. 12 component-wise over any math namespace ``ops`` (torch, CasADi, numpy).

    Returns the tuple ``(sdot, ddot, mudot, vdot, deltadot)``. ``s`` does not enter: the
    curvature at ``s`` is passed in as ``kappa``.
    """
    del s
    beta = slip_angle(delta, params, ops)
    sdot = v * ops.cos(mu + beta) / (1 - d * kappa)
    ddot = v * ops.sin(mu + beta)
    mudot = v / params.l_r * ops.sin(beta) - kappa * sdot
    return sdot, ddot, mudot, u_a, u_omega


def check_singularity(d: Tensor, kappa: Tensor, params: VehicleParams) -> None:
    """Raise :class:`CurvilinearSingularityError` where ``1 - d*kappa`` is below the margin."""
    denom = 1 - d * kappa
    bad = ~(denom >= params.singularity_margin)
    if bool(bad.any()):
        idx = bad.nonzero()[0].tolist()
        raise CurvilinearSingularityError(
            f"1 - d*kappa = {float(denom[tuple(idx)]):.4g} < margin {params.singularity_margin} at index {idx} "
            f"(d = {float(d[tuple(idx)]):.4g} m, kappa = {float(kappa[tuple(idx)]):.4g} 1/m): the car is at the "
            "centre of curvature and the curvilinear frame is undefined"
        )


def _check_shapes(x: Tensor, u: Tensor | None) -> None:
    if x.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"state x must have shape (..., {STATE_DIM}), got {tuple(x.shape)}")
    if u is not None and u.shape[-1:] != (CONTROL_DIM,):
        raise ValueError(f"control u must have shape (..., {CONTROL_DIM}), got {tuple(u.shape)}")


def derivative(x: Tensor, u: Tensor, kappa: Tensor | float, params: VehicleParams = VehicleParams(),
               check: bool = True) -> Tensor:
    """``xdot = f(x) + g(x) u`` of eq. 12.

    Args:
        x: state ``(..., 5)``.
        u: control ``(..., 2)``; broadcasts against ``x``'s batch dimensions.
        kappa: road curvature at ``x[..., S]`` [1/m], shape ``(...)`` or a float.
        params: vehicle geometry.
        check: raise :class:`CurvilinearSingularityError` near ``1 - d*kappa = 0``.

    Returns:
        ``xdot`` of shape ``(..., 5)``, same dtype as ``x``.
    """
    _check_shapes(x, u)
    kappa = torch.as_tensor(kappa, dtype=x.dtype, device=x.device)
    if check:
        check_singularity(x[..., D], kappa, params)
    parts = rhs(x[..., S], x[..., D], x[..., MU], x[..., V], x[..., DELTA], u[..., U_A], u[..., U_OMEGA],
                kappa, params)
    return torch.stack(torch.broadcast_tensors(*parts), dim=-1)


def control_affine(x: Tensor, kappa: Tensor | float, params: VehicleParams = VehicleParams(),
                   check: bool = True) -> tuple[Tensor, Tensor]:
    """The control-affine split ``xdot = f(x) + g(x) u``.

    Args:
        x: state ``(..., 5)``.
        kappa: curvature ``(...)`` or float [1/m].

    Returns:
        ``f`` of shape ``(..., 5)`` and ``g`` of shape ``(..., 5, 2)``.
    """
    _check_shapes(x, None)
    f = derivative(x, torch.zeros(x.shape[:-1] + (CONTROL_DIM,), dtype=x.dtype, device=x.device), kappa,
                   params, check)
    g = torch.zeros(x.shape[:-1] + (STATE_DIM, CONTROL_DIM), dtype=x.dtype, device=x.device)
    g[..., V, U_A] = 1.0
    g[..., DELTA, U_OMEGA] = 1.0
    return f, g


CurvatureFn = Callable[[Tensor], Tensor]


def rk4(xdot: Callable, x, dt: float):
    """One classical Runge-Kutta step of ``dx/dt = xdot(x)`` over any array type with
    ``+`` and ``*`` (torch tensors, CasADi symbols): the one RK4 of the project.

    Args:
        xdot: the right-hand side, the control held constant inside it (zero-order hold).
        x: the state.
        dt: step [s].

    Returns:
        ``x + dt/6 (k1 + 2 k2 + 2 k3 + k4)``.
    """
    k1 = xdot(x)
    k2 = xdot(x + 0.5 * dt * k1)
    k3 = xdot(x + 0.5 * dt * k2)
    k4 = xdot(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4_step(x: Tensor, u: Tensor, dt: float, kappa_fn: CurvatureFn, params: VehicleParams = VehicleParams(),
             check: bool = True) -> Tensor:
    """One :func:`rk4` step of eq. 12 with ``u`` held constant (zero-order hold).

    The curvature is looked up at each stage's own ``s`` (``kappa_fn(s)``), so a step that
    crosses a curvature change sees it.

    Args:
        x: state ``(..., 5)``.
        u: control ``(..., 2)``.
        dt: step [s], positive.
        kappa_fn: maps arc length ``(...)`` [m] to curvature ``(...)`` [1/m],
            e.g. :meth:`attclf.road.Road.kappa`.

    Returns:
        the next state ``(..., 5)``.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive and finite, got {dt!r}")

    def xdot(y: Tensor) -> Tensor:
        return derivative(y, u, kappa_fn(y[..., S]), params, check)

    return rk4(xdot, x, dt)


def plant_step(x: Tensor, u: Tensor, dt: float, kappa_fn: CurvatureFn, params: VehicleParams = VehicleParams(),
               check: bool = True, noise: Tensor | None = None) -> Tensor:
    """Advance the *car* (not the model) by ``dt``: :func:`rk4_step` plus its physical limits.

    The steering column has a mechanical stop at ``|delta| = delta_max`` and the speed stays
    in ``[v_min, v_max]`` (no reversing, a governed top speed). These are properties of the
    plant, not of the control: the commanded ``u`` is applied as given and the state is held
    at the stop, exactly as a rack hitting its end stop would. Controllers that respect the
    bounds never touch the stops.

    Args:
        x: state ``(..., 5)``; u: control ``(..., 2)``; dt [s]; kappa_fn as in :func:`rk4_step`.
        noise: process noise ``(..., 5)`` added to the integrated state, before the limits
            (the stops hold whatever the noise).

    Returns:
        the next state ``(..., 5)``.
    """
    nxt = rk4_step(x, u, dt, kappa_fn, params, check)
    if noise is not None:
        nxt = nxt + noise
    delta = torch.clamp(nxt[..., DELTA], -params.delta_max, params.delta_max)
    v = torch.clamp(nxt[..., V], params.v_min, params.v_max)
    return torch.cat((nxt[..., :V], v.unsqueeze(-1), delta.unsqueeze(-1)), dim=-1)
