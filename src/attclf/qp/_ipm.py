"""The interior-point path of :mod:`attclf.qp`: QPs past the enumeration limit.

A batched dense primal-dual interior-point method (Mehrotra predictor-corrector) for

    min 0.5 z'Qz + p'z   s.t.   G z + s = h, s >= 0,   A z = b,        Q positive semidefinite,

then a polish: the rows with ``lam > s`` are taken as the active set S and the KKT system of S,

    [[Q, G_S', A'], [G_S, 0, 0], [A, 0, 0]] [z; lam_S; nu] = [-p; h_S; b],

is solved exactly, so z is exact to round-off wherever S is right (checked afterwards in
absolute terms by the caller). The backward pass is the implicit differentiation of that same
system, as on the enumeration paths. Tensors are batch first, float64, on the inputs' device;
each iteration factors one ``(n + q) x (n + q)`` system per problem.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from attclf.qp._checks import _amax, kkt_residual
from attclf.qp._tolerances import QPTolerances

__all__ = ["ipm_solve"]

_MAX_ITER = 60
_STEP = 0.99  # fraction of the step to the boundary of s, lam > 0


def _mv(M: Tensor, x: Tensor) -> Tensor:
    return (M @ x[..., None])[..., 0]


def ipm_solve(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, A: Tensor, b: Tensor,
              tol: QPTolerances) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Batch-first float64 ``Q (B,n,n), p (B,n), G (B,m,n), h (B,m), A (B,q,n), b (B,q)`` ->
    ``z (B,n)``, ``lam (B,m)``, ``nu (B,q)``, ``active (B,m)`` bool, ``polished (B,)`` bool and
    ``residual (B,)``, the relative KKT residual of the result (:func:`attclf.qp._checks.kkt_residual`).
    Needs ``m >= 1`` (a zero row ``0 z <= 1`` stands in for none).
    Differentiable through z, lam and nu (implicit differentiation of the polished KKT system)."""
    return _IPMQP.apply(Q, p, G, h, A, b, tol)[:6]


def _iterate(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, A: Tensor, b: Tensor, tol: float) -> tuple[Tensor, ...]:
    """Mehrotra predictor-corrector iterations: ``z, s, lam, nu``."""
    B, m, n = G.shape
    q = A.shape[1]
    f64 = torch.float64
    eye_q = torch.zeros(B, q, q, dtype=f64, device=Q.device)

    def factor(D: Tensor):
        K = torch.cat([torch.cat([Q + G.mT @ (D[..., None] * G), A.mT], 2), torch.cat([A, eye_q], 2)], 1)
        LU, pivots, _ = torch.linalg.lu_factor_ex(K)  # a singular K gives non-finite steps: stopped below
        return LU, pivots

    def solve(LU, rhs_z: Tensor, rhs_e: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.linalg.lu_solve(*LU, torch.cat([rhs_z, rhs_e], 1)[..., None])[..., 0]
        return x[:, :n], x[:, n:]

    # start: the least-squares point of the equalities, then s and lam shifted to >= 1
    LU = factor(torch.ones(B, m, dtype=f64, device=Q.device))
    z, nu = solve(LU, -p + _mv(G.mT, h), b)
    s = h - _mv(G, z)
    s = s + (1 - s.amin(1, keepdim=True)).clamp(min=0)
    lam = torch.ones_like(s)
    scale_d = 1 + torch.cat([p.abs(), Q.abs().flatten(1)], 1).amax(1)
    scale_p = 1 + torch.cat([h.abs(), b.abs()], 1).amax(1)
    stuck = torch.zeros(B, dtype=torch.bool, device=Q.device)
    for _ in range(_MAX_ITER):
        r_d = _mv(Q, z) + p + _mv(G.mT, lam) + _mv(A.mT, nu)
        r_p = _mv(G, z) + s - h
        r_e = _mv(A, z) - b
        mu = (s * lam).sum(1) / max(m, 1)
        # converged: residuals and duality measure small, and every row's slack or multiplier
        # small enough to tell the active set for the polish (a row where both vanish is
        # degenerate: either choice gives the same point)
        split = _amax(torch.minimum(s / scale_p[:, None], lam / scale_d[:, None]))
        done = (_amax(r_d.abs()) <= tol * scale_d) & (_amax(r_p.abs()) <= tol * scale_p) \
            & (_amax(r_e.abs()) <= tol * scale_p) & (mu <= tol * scale_d * scale_p) & (split <= tol ** 0.5)
        # stalled at the boundary (no complementarity left to trade for feasibility): the
        # polish and the caller's check decide
        done = done | (mu <= tol ** 2 * scale_d * scale_p) | stuck
        if bool(done.all()):
            break
        D = lam / s
        LU = factor(D)

        def direction(r_c: Tensor):
            rhs = -r_d - _mv(G.mT, (-r_c + lam * r_p) / s)
            dz, dnu = solve(LU, rhs, -r_e)
            ds = -r_p - _mv(G, dz)
            dlam = (-r_c - lam * ds) / s
            return dz, ds, dlam, dnu

        def step(ds: Tensor, dlam: Tensor) -> Tensor:
            ratio = torch.cat([torch.where(ds < 0, -s / ds, torch.inf), torch.where(dlam < 0, -lam / dlam, torch.inf)], 1)
            return ratio.amin(1).clamp(max=1.0)

        _, ds_a, dlam_a, _ = direction(s * lam)
        a = step(ds_a, dlam_a)[:, None]
        mu_aff = ((s + a * ds_a) * (lam + a * dlam_a)).sum(1) / max(m, 1)
        sigma = (mu_aff / mu.clamp(min=1e-300)).clamp(0, 1) ** 3
        dz, ds, dlam, dnu = direction(s * lam + ds_a * dlam_a - (sigma * mu)[:, None])
        a = (_STEP * step(ds, dlam))[:, None]
        # a step that is not finite (a Newton system singular at the boundary) is not taken:
        # the problem keeps its last iterate, for the polish
        finite = torch.cat([a * dz, a * ds, a * dlam, a * dnu], 1).isfinite().all(1)
        stuck = stuck | ~finite
        keep = (done | stuck)[:, None]
        z = torch.where(keep, z, z + a * dz)
        s = torch.where(keep, s, s + a * ds)
        lam = torch.where(keep, lam, lam + a * dlam)
        nu = torch.where(keep, nu, nu + a * dnu)
    return z, s, lam, nu


def _kkt(Q: Tensor, G: Tensor, A: Tensor, active: Tensor) -> Tensor:
    """The KKT matrix of the active set: ``[[Q, G_S', A'], [G_S, I_off, 0], [A, 0, 0]]``; rows off
    S get an identity block so that their multiplier is 0."""
    B, m, _n = G.shape
    q = A.shape[1]
    f64 = torch.float64
    M = active.to(f64)
    Gs = M[..., None] * G
    zeros = lambda *s: torch.zeros(B, *s, dtype=f64, device=Q.device)  # noqa: E731
    return torch.cat([
        torch.cat([Q, Gs.mT, A.mT], 2),
        torch.cat([Gs, torch.diag_embed(1 - M), zeros(m, q)], 2),
        torch.cat([A, zeros(q, m), zeros(q, q)], 2),
    ], 1)


class _IPMQP(torch.autograd.Function):
    """``(Q, p, G, h, A, b, tol) -> (z, lam, nu, active, polished, residual, K)``; K is the polished KKT
    matrix the backward pass solves with."""

    @staticmethod
    def forward(Q, p, G, h, A, b, tol):
        _B, m, n = G.shape
        z, s, lam, nu = _iterate(Q, p, G, h, A, b, tol.ipm)
        active = lam > s
        K = _kkt(Q, G, A, active)
        rhs = torch.cat([-p, active * h, b], 1)
        x, info = torch.linalg.solve_ex(K, rhs[..., None])
        x = x[..., 0]
        zp, lp, np_ = x[:, :n], x[:, n:n + m] * active, x[:, n + m:]
        # the polished point when S was right (its residual is then round-off), else the iterate
        before = kkt_residual(Q, p, G, h, z, lam, A, b, nu)
        after = kkt_residual(Q, p, G, h, zp, lp, A, b, np_)
        polished = (info == 0) & x.isfinite().all(1) & (after <= before)
        keep = polished[:, None]
        z, lam, nu = torch.where(keep, zp, z), torch.where(keep, lp, lam), torch.where(keep, np_, nu)
        return z, lam, nu, active, polished, torch.where(polished, after, before), K

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        z, lam, nu, active, polished, residual, K = output
        ctx.save_for_backward(z, lam, nu, active, K)
        ctx.mark_non_differentiable(active, polished, residual, K)

    @staticmethod
    @once_differentiable
    def backward(ctx, gz, glam, gnu, *_unused):
        # K [vz; vlam; vnu] = [gz; glam_S; gnu] (K is symmetric), then as in the enumeration
        # paths: dp = -vz, dQ = -sym(vz z'), dG = -(lam vz' + vlam z'), dh = vlam,
        # dA = -(nu vz' + vnu z'), db = vnu.
        z, lam, nu, active, K = ctx.saved_tensors
        n, m = z.shape[1], lam.shape[1]
        v = torch.linalg.solve(K, torch.cat([gz, glam * active, gnu], 1)[..., None])[..., 0]
        vz, vlam, vnu = v[:, :n], v[:, n:n + m] * active, v[:, n + m:]
        outer = lambda a, c: a[..., :, None] * c[..., None, :]  # noqa: E731
        gQ = -0.5 * (outer(vz, z) + outer(z, vz))
        gG = -(outer(lam, vz) + outer(vlam, z))
        gA = -(outer(nu, vz) + outer(vnu, z))
        return gQ, -vz, gG, vlam, gA, vnu, None
