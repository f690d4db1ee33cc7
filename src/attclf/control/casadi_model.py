"""The car model of :mod:`attclf.dynamics` in CasADi, for the NMPC expert.

Nothing here re-derives eq. 12: :func:`casadi_rhs` calls :func:`attclf.dynamics.rhs` with a
CasADi math namespace, so the torch model and the NMPC's model are one piece of code (and
``tests/control/test_nmpc.py`` checks they agree to rounding).

The road ahead enters as a *curvature table*: ``M`` samples ``kappa_j = kappa(s_origin + j*h)``
on a uniform grid of step ``h`` [m], interpolated piecewise linearly in the predicted ``s``
(:func:`kappa_table`). Road curvature profiles are themselves piecewise linear, so the table is
exact except within one cell of a road knot; outside the table the end values continue.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca

from attclf.dynamics import (
    CONTROL_DIM,
    DELTA,
    MU,
    STATE_DIM,
    U_A,
    U_OMEGA,
    D,
    S,
    V,
    VehicleParams,
    rhs,
)
from attclf.dynamics import rk4 as dynamics_rk4

CASADI_OPS = SimpleNamespace(sin=ca.sin, cos=ca.cos, tan=ca.tan, atan=ca.atan)


def casadi_rhs(x: ca.SX, u: ca.SX, kappa: ca.SX, params: VehicleParams) -> ca.SX:
    """``xdot`` of eq. 12 as a ``(5, 1)`` CasADi column; ``x (5,)``, ``u (2,)``, ``kappa`` scalar [1/m]."""
    parts = rhs(x[S], x[D], x[MU], x[V], x[DELTA], u[U_A], u[U_OMEGA], kappa, params, CASADI_OPS)
    return ca.vertcat(*parts)


def kappa_table(s: ca.SX, s_origin: ca.SX, h: float, table: ca.SX) -> ca.SX:
    """Piecewise-linear curvature [1/m] at arc length ``s`` [m] from ``table (M,)`` sampled at
    ``s_origin + j*h``, held constant beyond both ends.

    Written as ``kappa_0 + sum_j (kappa_{j+1} - kappa_j) * clip((s - s_j)/h, 0, 1)``: a sum of
    ramps, so the whole expression stays in SX (no lookup node) and its derivative in ``s`` is
    the local slope.
    """
    m = table.numel()
    t = (s - s_origin) / h
    out = table[0]
    for j in range(m - 1):
        out = out + (table[j + 1] - table[j]) * ca.fmin(ca.fmax(t - j, 0), 1)
    return out


def rk4(x: ca.SX, u: ca.SX, dt: float, kappa_fn, params: VehicleParams) -> ca.SX:
    """One :func:`attclf.dynamics.rk4` step with ``u`` held, the curvature looked up at each
    stage's own ``s`` (as :func:`attclf.dynamics.rk4_step` does)."""

    def xdot(y):
        return casadi_rhs(y, u, kappa_fn(y[S]), params)

    return dynamics_rk4(xdot, x, dt)


def derivative_function(params: VehicleParams) -> ca.Function:
    """``f(x (5), u (2), kappa) -> xdot (5)`` as a CasADi Function."""
    x, u, kappa = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", CONTROL_DIM), ca.SX.sym("kappa")
    return ca.Function("xdot", [x, u, kappa], [casadi_rhs(x, u, kappa, params)], ["x", "u", "kappa"], ["xdot"])


def rk4_function(params: VehicleParams, dt: float, table_size: int, h: float) -> ca.Function:
    """``F(x (5), u (2), s_origin, table (M)) -> x_next (5)``: one RK4 step on the table road."""
    x, u = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", CONTROL_DIM)
    s_origin, table = ca.SX.sym("s_origin"), ca.SX.sym("table", table_size)
    nxt = rk4(x, u, dt, lambda s: kappa_table(s, s_origin, h, table), params)
    return ca.Function("rk4", [x, u, s_origin, table], [nxt], ["x", "u", "s_origin", "table"], ["x_next"])
