"""Obstacle barriers: a high-order control barrier function (HOCBF) per obstacle, in closed form.

An obstacle sits at ``(s_o, d_o)`` in the road's curvilinear frame with half-extents
``(a_s, a_d)`` that already include the car's own half-size and a margin (:func:`inflate`). Its
barrier is the superellipse norm of even power ``p`` (:class:`Footprint`, ``POWER = 8`` by
default) minus one

    b(x) = ( ((s - s_o) / a_s)^p + ((d - d_o) / a_d(mu))^p )^(1/p) - 1     (b >= 0: outside)

The norm (not its ``p``-th power) grows like a distance, so ``b' / b`` stays of the order of
``v / distance`` far away and the class-K gains keep one meaning at every range; its ``p``-th
power would decay like ``distance^p`` and need gains of ``p v / distance``.

The car's centre must avoid a rectangle (the obstacle grown by the car's footprint and the
margin, half-extents ``(A_s, A_d)``). :func:`inflate` scales them by ``(k_s, k_d)`` with
``k_s^-p + k_d^-p = 1``, so the superellipse passes through the rectangle's corners and, being
convex, contains it: ``k_s = k_d = 2^(1/p)`` by default (1.09 for ``p = 8``, a boxy shape; an
ellipse would need 1.41, wider than the free part of a lane), or a ``stretch`` ``k_s > 1`` that
trades length for width (``p = 2``, ``k_s = 2.5``: ``k_d = 1.09``, the CBF-CLF-QP's default). The shape decides how the QP
avoids: on the flat rear face of the boxy one the gradient points back along the road and only
braking raises ``b`` (the car slows nearly to a stop, then turns hard round the corner), while
the long ellipse's gradient has a lateral part from far behind, so steering raises ``b`` and
the car moves aside at speed.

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
* the car is a rectangle turned by its heading error ``mu`` against the road. With a road-aligned
  :class:`Footprint` (``heading_eps=None``) the margin alone must cover what turning adds
  (about ``half_length |sin mu|`` across the road; 0.3 m: ``|mu| <~ 0.13 rad``). A
  heading-aware one grows the lateral half-extent by the turned car's bounding box instead
  (:class:`BarrierShape`): ``a_d(mu) = k_d (half_width_o + margin + W cos mu + L sigma(mu))``
  with ``sigma = sqrt(sin^2 mu + eps^2) >= |sin mu|``, a smooth (C^inf, so the
  relative-degree-2 HOCBF has its second derivatives) upper bound of the box for
  ``|mu| <= pi/2`` (beyond, the car is turned across the road). Along the road the turned box
  reaches at most ``hypot(L, W)`` (0.17 m more than ``L`` for the default car), and the
  constant ``a_s`` grows by that: a ``mu``-dependent ``a_s`` would rescale ``b`` by the heading
  far behind the obstacle. So ``b >= 0`` keeps the turned car's box the margin clear.
  ``mu' = v sin(beta) / l_r - kappa s'`` has no control in it, so ``b(s, d, mu)`` keeps
  relative degree 2 for both controls (``L_g b = 0``), and turning back towards the road
  direction raises ``b`` too;
* the barrier is symmetric about ``d = d_o``: a car aimed exactly at an obstacle's centre line
  has ``db/dd = 0`` there and can only brake. Real obstacles sit off the lane centre, and the CLF
  pulls the car back to it, so the barrier's gradient picks a side.

The gains ``p1, p2`` [1/s] may come from a network (BarrierNet, Xiao et al. 2021), as the
attention ``k1, k2, c1`` does for the CLF: every term here is differentiable in them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from attclf.clf.footprint import OBSTACLE_DIM, POWER, BarrierShape, Footprint, inflate, inflate_one
from attclf.dynamics import MATH_OPS, TORCH_OPS, VehicleParams, slip_angle
from attclf.state import DELTA, MU, STATE_DIM, D, S, V

__all__ = ["OBSTACLE_DIM", "POWER", "BarrierShape", "BarrierTerms", "Footprint", "barrier_terms_one",
           "hocbf_constraint", "hocbf_rows_one", "inflate", "inflate_one", "obstacle_barrier",
           "obstacle_barrier_terms", "psi1"]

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


def obstacle_barrier(x: Tensor, obstacles: Tensor, shape: BarrierShape = BarrierShape()) -> Tensor:
    """``b(x)`` of the module docstring, ``(..., K)``.

    Args:
        x: state ``(..., 5)`` = ``(s, d, mu, v, delta)``.
        obstacles: ``(..., K, 4)`` = ``(s_o, d_o, a_s, a_d)`` [m], broadcast against ``x``.
        shape: the power and, heading-aware, the turned car (:attr:`Footprint.shape`).
    """
    _check_obstacles(x, obstacles)
    g_d = _axes(obstacles[..., 3], shape, _heading(x[..., MU].unsqueeze(-1), shape, TORCH_OPS))[0]
    rs = (x[..., S].unsqueeze(-1) - obstacles[..., 0]) / obstacles[..., 2]
    rd = (x[..., D].unsqueeze(-1) - obstacles[..., 1]) * g_d
    return torch.linalg.vector_norm(torch.stack((rs, rd), dim=-1), ord=shape.power, dim=-1) - 1


def obstacle_barrier_terms(x: Tensor, kappa: Tensor | float, obstacles: Tensor,
                           params: VehicleParams = VehicleParams(), check: bool = True,
                           shape: BarrierShape = BarrierShape()) -> BarrierTerms:
    """``b``, ``L_f b``, ``L_f^2 b`` and ``L_g L_f b`` of every obstacle, in closed form.

    With ``theta = mu + beta``, ``D = 1 - d kappa`` and eq. 12 (``kappa`` constant):
    ``s' = v cos(theta) / D``, ``d' = v sin(theta)``, ``mu' = v sin(beta) / l_r - kappa s'``,
    ``theta' = mu' + beta'(delta) u_omega``, ``v' = u_a``, so

        d''  = v cos(theta) mu' + sin(theta) u_a + v cos(theta) beta' u_omega
        s''  = (-v sin(theta) mu' + v cos(theta) kappa d' / D) / D
               + cos(theta) / D u_a - v sin(theta) beta' / D u_omega
        mu'' = sin(beta) / l_r u_a + v cos(beta) beta' / l_r u_omega - kappa s''

    With ``g_s = 1 / a_s(mu)`` (constant for a road-aligned footprint), ``r_s = (s - s_o) g_s``
    (``r_d`` likewise), ``r_s' = s' g_s + (s - s_o) g_s' mu'`` and
    ``r_s'' = s'' g_s + 2 s' g_s' mu' + (s - s_o) (g_s'' mu'^2 + g_s' mu'')`` (``'`` on ``g``:
    by ``mu``); the norm ``N = |(r_s, r_d)|_p = b + 1`` at ``t = r / N`` (``|t| <= 1``, so no
    power overflows) has ``N_s = t_s^(p-1)``, ``N_ss = (p-1) t_s^(p-2) (1 - t_s^p) / N``,
    ``N_sd = -(p-1) (t_s t_d)^(p-1) / N`` (``N_d``, ``N_dd`` likewise), and then
    ``b' = N_s r_s' + N_d r_d'`` and
    ``b'' = N_ss r_s'^2 + 2 N_sd r_s' r_d' + N_dd r_d'^2 + N_s r_s'' + N_d r_d''``.

    Args:
        x: state ``(..., 5)``.
        kappa: road curvature at ``s`` ``(...)`` [1/m].
        obstacles: ``(..., K, 4)`` = ``(s_o, d_o, a_s, a_d)`` [m].
        params: vehicle geometry.
        check: validate the inputs and the curvilinear singularity.
        shape: the power and, heading-aware, the turned car (:attr:`Footprint.shape`).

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
    axes = (1 / obstacles[..., 2], *_axes(obstacles[..., 3], shape, _heading(mu, shape, TORCH_OPS)))
    e_s, e_d = s - obstacles[..., 0], d - obstacles[..., 1]  # offsets (..., K)
    rs, rd = e_s * axes[0], e_d * axes[1]
    # The car's centre at an obstacle's centre has no barrier gradient; the floor keeps it finite.
    N = torch.linalg.vector_norm(torch.stack((rs, rd), dim=-1), ord=shape.power, dim=-1).clamp(min=1e-9)
    Lfb, Lf2b, LgLfb_a, LgLfb_w = _lie(rs / N, rd / N, N, e_s, e_d, axes, motion, shape.power)
    return BarrierTerms(N - 1, Lfb, Lf2b, torch.stack((LgLfb_a, LgLfb_w), dim=-1))


def _heading(mu, shape: BarrierShape, ops) -> tuple | None:
    """What ``a_d(mu)`` needs of the heading, once per state: ``(sin mu, cos mu, sigma, sigma',
    sigma'')`` with ``sigma = sqrt(sin^2 mu + eps^2)`` (None when road-aligned)."""
    if shape.eps is None:
        return None
    sin_m, cos_m = ops.sin(mu), ops.cos(mu)
    sigma = (sin_m**2 + shape.eps**2) ** 0.5  # smooth |sin mu|
    sigma1 = sin_m * cos_m / sigma
    return sin_m, cos_m, sigma, sigma1, (cos_m**2 - sin_m**2 - sigma1**2) / sigma


def _axes(a_d, shape: BarrierShape, heading: tuple | None) -> tuple:
    """``(g_d, g_d', g_d'')``: ``g_d = 1 / a_d(mu)`` and its derivatives by ``mu`` (zero when
    road-aligned) from :func:`_heading` (tensors or floats)."""
    if heading is None:
        return 1 / a_d, 0.0, 0.0
    L, W = shape.half_length, shape.half_width
    sin_m, cos_m, sigma, sigma1, sigma2 = heading
    g = 1 / (a_d + W * cos_m + L * sigma)
    a1, a2 = -W * sin_m + L * sigma1, -W * cos_m + L * sigma2  # a_d', a_d''
    return g, -a1 * g**2, (2 * a1**2 * g - a2) * g**2


def _motion(d, mu, v, delta, kappa, params: VehicleParams, ops) -> tuple:
    """What the barrier's Lie derivatives need of the plant (eq. 12), written once over ``ops``
    (tensors or floats): ``s'``, ``d'``, ``mu'``, the drift of ``s''``, ``d''``, ``mu''``, and
    their derivatives by ``(u_a, u_omega)``."""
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
    # d(s'', d'', mu'') / d(u_a, u_omega)
    ds_ua, ds_uw = cos_t * inv_D, -v * sin_t * dbeta * inv_D
    dd_ua, dd_uw = sin_t, v * cos_t * dbeta
    dmu_ua = ops.sin(beta) / params.l_r - kappa * ds_ua
    dmu_uw = v * ops.cos(beta) * dbeta / params.l_r - kappa * ds_uw
    return (s_dot, d_dot, mu_dot, s_dd0, d_dd0, -kappa * s_dd0,
            (ds_ua, ds_uw), (dd_ua, dd_uw), (dmu_ua, dmu_uw))


def _lie(ts, td, N, e_s, e_d, axes: tuple, motion: tuple, n: int) -> tuple:
    """``(L_f b, L_f^2 b, (L_g L_f b)_a, (L_g L_f b)_omega)`` of the superellipse norm ``N`` of
    power ``n`` at the normalised offsets ``ts = rs / N``, ``td = rd / N``, the offsets
    ``e_s = s - s_o``, ``e_d = d - d_o`` and ``axes = (1 / a_s, *_axes(...))`` (tensors or floats)."""
    s_dot, d_dot, mu_dot, s_dd0, d_dd0, mu_dd0, ds_u, dd_u, dmu_u = motion
    g_s, g_d, g_d1, g_d2 = axes
    N_s, N_d = ts ** (n - 1), td ** (n - 1)
    N_ss = (n - 1) * ts ** (n - 2) * (1 - ts**n) / N
    N_dd = (n - 1) * td ** (n - 2) * (1 - td**n) / N
    N_sd = -(n - 1) * (ts * td) ** (n - 1) / N
    # r' and the drift of r'' of both scaled offsets; the heading enters through g_d(mu)
    rs1, rs2 = s_dot * g_s, s_dd0 * g_s
    rd1 = d_dot * g_d + e_d * g_d1 * mu_dot
    rd2 = d_dd0 * g_d + 2 * d_dot * g_d1 * mu_dot + e_d * (g_d2 * mu_dot**2 + g_d1 * mu_dd0)
    Lfb = N_s * rs1 + N_d * rd1
    Lf2b = N_ss * rs1**2 + 2 * N_sd * rs1 * rd1 + N_dd * rd1**2 + N_s * rs2 + N_d * rd2
    Lg = [N_s * ds_u[j] * g_s + N_d * (dd_u[j] * g_d + e_d * g_d1 * dmu_u[j]) for j in (0, 1)]
    return Lfb, Lf2b, Lg[0], Lg[1]


def barrier_terms_one(x: Sequence[float], kappa: float, obstacles: Sequence[Sequence[float]],
                      params: VehicleParams = VehicleParams(),
                      shape: BarrierShape = BarrierShape()) -> list[tuple[float, float, float, float, float]]:
    """:func:`obstacle_barrier_terms` of one frame on Python floats (a control step, where each
    torch call would cost more than its arithmetic): the same closed form, term for term.

    No checks: the caller validates what :func:`obstacle_barrier_terms` checks (finite inputs,
    positive half-extents, ``1 - d kappa`` above the singularity margin).

    Args:
        x: ``(s, d, mu, v, delta)`` [m, m, rad, m/s, rad], five floats.
        kappa: curvature at ``s`` [1/m].
        obstacles: ``K`` rows ``(s_o, d_o, a_s, a_d)`` [m] (inflated, :func:`inflate`).
        params: vehicle geometry.
        shape: the power and, heading-aware, the turned car (:attr:`Footprint.shape`).

    Returns:
        One ``(b, L_f b, L_f^2 b, (L_g L_f b)_a, (L_g L_f b)_omega)`` per obstacle.
    """
    s, d, mu, v, delta = x
    motion = _motion(d, mu, v, delta, kappa, params, MATH_OPS)
    n, out, heading = shape.power, [], _heading(mu, shape, MATH_OPS)
    for s_o, d_o, a_s, a_d in obstacles:
        axes = (1 / a_s, *_axes(a_d, shape, heading))
        e_s, e_d = s - s_o, d - d_o
        rs, rd = e_s * axes[0], e_d * axes[1]
        # the norm scaled by the larger offset: a Python float power raises on overflow, where
        # torch's would give inf
        big = max(abs(rs), abs(rd))
        N = max(big * ((rs / big) ** n + (rd / big) ** n) ** (1 / n) if big > 0 else 0.0, 1e-9)
        Lfb, Lf2b, LgLfb_a, LgLfb_w = _lie(rs / N, rd / N, N, e_s, e_d, axes, motion, n)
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
