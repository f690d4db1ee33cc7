"""The interior-point path of :mod:`attclf.qp`: QPs past the enumeration limit.

A batched dense primal-dual interior-point method (Mehrotra predictor-corrector) for

    min 0.5 z'Qz + p'z   s.t.   G z + s = h, s >= 0,   A z = b,        Q positive semidefinite,

in three stages:

1. :func:`reduce_equalities`: ``A = U S V'`` (batched SVD); the rows of ``S V'`` with a
   singular value above ``_RANK`` times the largest replace ``A z = b`` (``U' b`` their right
   side), so dependent equality rows (``a`` and ``2 a``) drop out and the Newton systems stay
   regular. An inconsistent right side is left to the final check (and the diagnosis).
2. :func:`_iterate`: Mehrotra predictor-corrector steps on the regularised Newton system
   ``[[Q + G' D G + rho I, A'], [A, -delta I]]`` (``D = lam / s``), 0.99 of the way to the
   boundary.
3. :func:`_polish`: the rows with ``lam > s`` (in relative units) are taken as the active set
   S and the KKT system of S,

       [[Q, G_S', A'], [G_S, 0, 0], [A, 0, 0]] [z; lam_S; nu] = [-p; h_S; b],

   is solved by the regularised factorisation and iterative refinement on the exact matrix
   (so dependent rows in S, e.g. more than n rows through a degenerate vertex, need no
   special case). S is then corrected as in a primal-dual active-set method (rows with
   ``lam < 0`` leave, violated rows join) and solved again, a few times; the best point by
   the relative KKT residual is kept.

z is then exact to round-off wherever S is right (checked afterwards in absolute terms by the
caller). The backward pass is the implicit differentiation of the polished KKT system, as on
the enumeration paths. Tensors are batch first, float64, on the inputs' device.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from attclf.qp import _ipm_kernel
from attclf.qp._checks import _amax, kkt_residual
from attclf.qp._tolerances import QPTolerances

__all__ = ["ipm_forward", "ipm_solve", "reduce_equalities"]

_MAX_ITER = 60
_STEP = 0.99  # fraction of the step to the boundary of s, lam > 0
_RANK = 1e-10  # singular values of A below this times the largest count as zero
_REG = 1e-11  # static regularisation of the Newton and polish systems, relative to the data
_REFINE = 3  # refinement steps of a polish solve on the exact KKT matrix
_POLISH = 6  # active-set corrections of the polish
_MU, _SPLIT = 1e-3, 0.75
_TARGET = 1e-4  # the polish goes on until the residual is this fraction of the tolerance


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


def ipm_forward(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, A: Tensor, b: Tensor,
                tol: QPTolerances) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """:func:`ipm_solve` without an autograd node (for callers that need no gradients)."""
    return _IPMQP.forward(Q, p, G, h, A, b, tol)[:6]


def reduce_equalities(A: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``A (B,q,n), b (B,q)`` -> ``Ar (B,k,n), br (B,k), kept (B,k)`` bool, ``U (B,q,k)``,
    ``k = min(q, n)``: ``Ar z = br`` holds the independent part of ``A z = b`` (rows not kept
    are zero), and ``nu = U nu_r`` maps the reduced rows' multipliers back (``A' U = Ar'``)."""
    U, S, Vh = torch.linalg.svd(A, full_matrices=False)
    kept = S / S.amax(1, keepdim=True).clamp(min=1e-300) > _RANK
    Sk = torch.where(kept, S, 0.0)
    return Sk[..., None] * Vh, torch.where(kept, _mv(U.mT, b), 0.0), kept, U


class _Data:
    """One batch's problem data and the scales of its residuals, shared by the stages."""

    def __init__(self, Q: Tensor, p: Tensor, G: Tensor, h: Tensor, A: Tensor, b: Tensor) -> None:
        self.Q, self.p, self.G, self.h, self.A, self.b = Q, p, G, h, A, b
        B, m, n = G.shape
        self.B, self.m, self.n, self.q = B, m, n, A.shape[1]
        self.scale_d = 1 + torch.cat([p.abs(), Q.abs().flatten(1)], 1).amax(1)
        self.scale_p = 1 + torch.cat([h.abs(), b.abs()], 1).amax(1)
        size = torch.cat([Q.abs().flatten(1), G.abs().flatten(1), A.abs().flatten(1)], 1).amax(1)
        self.reg = (_REG * (1 + size))[:, None]  # (B, 1)
        self.eye_n = torch.eye(n, dtype=Q.dtype, device=Q.device)

    def zeros(self, *shape: int) -> Tensor:
        return torch.zeros(self.B, *shape, dtype=self.Q.dtype, device=self.Q.device)


def _iterate(d: _Data, fill: Tensor, tol: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mehrotra predictor-corrector iterations: ``z, s, lam, nu``. ``fill (B,q)`` is 1 on
    equality rows that are zero (dropped by :func:`reduce_equalities`), whose multiplier stays 0."""
    Q, p, G, h, A, b = d.Q, d.p, d.G, d.h, d.A, d.b
    n, m = d.n, d.m
    lower = torch.diag_embed(fill - d.reg * (1 - fill))
    Qr = Q + d.reg[..., None] * d.eye_n

    def factor(D: Tensor):
        K = torch.cat([torch.cat([Qr + G.mT @ (D[..., None] * G), A.mT], 2), torch.cat([A, lower], 2)], 1)
        LU, pivots, _ = torch.linalg.lu_factor_ex(K)  # a singular K gives non-finite steps: stopped below
        return LU, pivots

    def solve(LU, rhs_z: Tensor, rhs_e: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.linalg.lu_solve(*LU, torch.cat([rhs_z, rhs_e], 1)[..., None])[..., 0]
        return x[:, :n], x[:, n:]

    # start: the least-squares point of the equalities, then s and lam shifted to >= 1
    LU = factor(torch.ones(d.B, m, dtype=Q.dtype, device=Q.device))
    z, nu = solve(LU, -p + _mv(G.mT, h), b)
    s = h - _mv(G, z)
    s = s + (1 - s.amin(1, keepdim=True)).clamp(min=0)
    lam = torch.ones_like(s)
    scale_d, scale_p = d.scale_d, d.scale_p
    stuck = torch.zeros(d.B, dtype=torch.bool, device=Q.device)
    for _ in range(_MAX_ITER):
        r_d = _mv(Q, z) + p + _mv(G.mT, lam) + _mv(A.mT, nu)
        r_p = _mv(G, z) + s - h
        r_e = _mv(A, z) - b
        mu = (s * lam).sum(1) / m
        # converged: residuals and duality measure small, and every row's slack or multiplier
        # small enough to tell the active set for the polish (a row where both vanish is
        # degenerate: either choice gives the same point)
        split = _amax(torch.minimum(s / scale_p[:, None], lam / scale_d[:, None]))
        done = (_amax(r_d.abs()) <= tol * scale_d) & (_amax(r_p.abs()) <= tol * scale_p) \
            & (_amax(r_e.abs()) <= tol * scale_p) & (mu <= _MU * tol * scale_d * scale_p) & (split <= tol ** _SPLIT)
        # stalled at the boundary (no complementarity left to trade for feasibility): the
        # polish and the caller's check decide
        done = done | (mu <= tol ** 2 * scale_d * scale_p) | stuck
        if bool(done.all()):
            break
        LU = factor(lam / s)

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
        mu_aff = ((s + a * ds_a) * (lam + a * dlam_a)).sum(1) / m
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


def _kkt(Q: Tensor, G: Tensor, A: Tensor, active: Tensor, fill: Tensor, reg: Tensor | float) -> Tensor:
    """The KKT matrix of the active set, ``[[Q + r I, G_S', A'], [G_S, I_off - r I_S, 0],
    [A, 0, I_fill - r I]]`` with ``r = reg`` (``(B, 1)`` or a float): rows off S (and dropped
    equality rows) get an identity block so that their multiplier is 0; ``reg = 0`` is the
    exact matrix."""
    B, m, n = G.shape
    q = A.shape[1]
    M = active.to(Q.dtype)
    Gs = M[..., None] * G
    r = reg if isinstance(reg, float) else reg[..., None]
    zeros = lambda *s: Q.new_zeros(B, *s)  # noqa: E731
    return torch.cat([
        torch.cat([Q + r * torch.eye(n, dtype=Q.dtype, device=Q.device), Gs.mT, A.mT], 2),
        torch.cat([Gs, torch.diag_embed(1 - M) - r * torch.diag_embed(M), zeros(m, q)], 2),
        torch.cat([A, zeros(q, m), torch.diag_embed(fill) - r * torch.diag_embed(1 - fill)], 2),
    ], 1)


def _refined_solve(K: Tensor, LU: tuple[Tensor, Tensor], rhs: Tensor) -> Tensor:
    """``K x = rhs (B, k)`` through the factorisation ``LU`` of a regularised ``K``, refined
    on ``K`` itself: each step divides the error by about ``1 + sigma / reg`` in every mode of
    singular value ``sigma``, and leaves a consistent singular system's null space alone."""
    x = torch.linalg.lu_solve(*LU, rhs[..., None])[..., 0]
    for _ in range(_REFINE):
        x = x + torch.linalg.lu_solve(*LU, (rhs - _mv(K, x))[..., None])[..., 0]
    return x


def _candidates(d: _Data, s: Tensor, lam: Tensor, z: Tensor) -> list[Tensor]:
    """Active sets to try first, ``(B, m)`` bool each: the rows ranked by ``lam |g|^2 / s`` (on
    the central path ``lam s = mu``, so active rows rank high and inactive ones low; the
    ``|g|^2`` makes it invariant to scaling a row), cut at the three largest gaps of that
    ranking's logarithm (at most n rows), and the rows where ``lam > s`` in relative units."""
    g2 = d.G.square().sum(2)
    score = torch.where(g2 > 0, lam.clamp(min=1e-300).log() - s.clamp(min=1e-300).log() + g2.clamp(min=1e-300).log(),
                        -torch.inf)
    ranked, order = score.sort(1, descending=True)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(d.m, device=z.device).expand_as(order))
    gaps = (ranked[:, :-1] - ranked[:, 1:]).nan_to_num(nan=0.0, posinf=torch.inf)
    gaps[:, d.n:] = -torch.inf  # at most n rows
    out = []
    if d.m > 1:
        top = gaps.topk(min(3, d.m - 1), dim=1).indices  # cut after rank k: k + 1 rows
        out = [rank <= top[:, j:j + 1] for j in range(top.shape[1])]
    row = d.h.abs() + d.G.abs().sum(2) * z.abs().amax(1, keepdim=True)
    out.append(lam * d.G.abs().amax(2) / d.scale_d[:, None] > s / row.clamp(min=1e-300))
    return out


def _polish(d: _Data, fill: Tensor, z: Tensor, s: Tensor, lam: Tensor, nu: Tensor,
            residual_tol: float) -> tuple[Tensor, ...]:
    """The active-set polish: ``z, lam, nu, active, polished, residual``, the best point by
    relative KKT residual among the iterate and the polished points (tried until every
    problem's is below ``residual_tol``, or the tries run out)."""
    n, m = d.n, d.m
    g_inf = d.G.abs().amax(2)
    best: tuple[Tensor, ...] = (z, lam, nu, torch.zeros_like(lam, dtype=torch.bool), torch.zeros(d.B, dtype=torch.bool, device=z.device),
            kkt_residual(d.Q, d.p, d.G, d.h, z, lam, d.A, d.b, nu))
    tries = _candidates(d, s, lam, z)
    active = tries[0]
    for it in range(len(tries) + _POLISH):
        if it < len(tries):
            active = tries[it]
        K = _kkt(d.Q, d.G, d.A, active, fill, 0.0)
        LU = torch.linalg.lu_factor_ex(_kkt(d.Q, d.G, d.A, active, fill, d.reg))[:2]
        x = _refined_solve(K, LU, torch.cat([-d.p, active * d.h, d.b], 1))
        zp, lp, np_ = x[:, :n], x[:, n:n + m] * active, x[:, n + m:]
        res = kkt_residual(d.Q, d.p, d.G, d.h, zp, lp, d.A, d.b, np_)
        better = (res < best[5]) & x.isfinite().all(1)
        best = tuple(torch.where(better.view(-1, *[1] * (old.ndim - 1)), new, old)
                     for old, new in zip(best, (zp, lp, np_, active, torch.ones_like(better), res)))
        if bool((best[5] <= residual_tol).all()):
            break
        if it >= len(tries) - 1:
            # primal-dual active-set correction of the last point: a row with a negative
            # multiplier leaves S, a violated row joins (in relative units, as the check
            # compares them)
            zb, lb = zp, lp
            slack = d.h - _mv(d.G, zb)
            c = (_mv(d.Q.abs(), zb.abs()) + d.p.abs()).amax(1, keepdim=True).clamp(min=1e-300)
            rowp = (d.h.abs() + d.G.abs().sum(2) * zb.abs().amax(1, keepdim=True)).clamp(min=1e-300)
            active = torch.where(x.isfinite().all(1, keepdim=True), lb * g_inf / c - slack / rowp > 0, best[3])
    return best


def _arrays(*xs: Tensor) -> list[np.ndarray]:
    return [np.ascontiguousarray(x.detach().numpy(), dtype=np.float64) for x in xs]


class _IPMQP(torch.autograd.Function):
    """``(Q, p, G, h, A, b, tol) -> (z, lam, nu, active, polished, residual, Ar, fill, reg, U)``: the
    reduced equality rows, their fill and the regularisation are kept for the backward pass,
    which factors the polished KKT system again."""

    @staticmethod
    def forward(Q, p, G, h, A, b, tol):
        B, q = A.shape[0], A.shape[1]
        if q:
            Ar, br, kept, U = reduce_equalities(A, b)
            fill = (~kept).to(Q.dtype)
        else:
            Ar, br, U, fill = A.new_zeros(A.shape), b, A.new_zeros(B, 0, 0), A.new_zeros(B, 0)
        size = torch.cat([Q.abs().flatten(1), G.abs().flatten(1), Ar.abs().flatten(1)], 1).amax(1)
        reg = (_REG * (1 + size))[:, None]
        if Q.device.type == "cpu" and _ipm_kernel.AVAILABLE:
            # the compiled loop of :mod:`attclf.qp._ipm_kernel`: the same stages for one problem
            # at a time (batched ops cost more than the arithmetic at these sizes)
            consts = (_REG, tol.ipm, _TARGET * tol.residual, _MAX_ITER, _STEP, _MU, _SPLIT, _REFINE, _POLISH)
            Qa, pa, Ga, ha, Ara, bra, filla, Ua, Aa, ba = _arrays(Q, p, G, h, Ar, br, fill, U, A, b)
            out = _ipm_kernel.forward(Qa, pa, Ga, ha, Ara, bra, filla, Ua, Aa, ba, consts)
            z, lam, nu, active, polished, residual = (torch.from_numpy(x) for x in out)
        else:
            d = _Data(Q, p, G, h, Ar, br)
            z, s, lam, nu = _iterate(d, fill, tol.ipm)
            z, lam, nu_r, active, polished, _ = _polish(d, fill, z, s, lam, nu, _TARGET * tol.residual)
            nu = _mv(U, nu_r) if q else nu_r
            residual = kkt_residual(Q, p, G, h, z, lam, A, b, nu)
        return z, lam, nu, active, polished, residual, Ar, fill, reg, U

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        Q, G = inputs[0], inputs[2]
        z, lam, nu, active, polished, residual, Ar, fill, reg, U = output
        ctx.save_for_backward(Q, G, z, lam, nu, active, Ar, fill, reg, U)
        ctx.mark_non_differentiable(active, polished, residual, Ar, fill, reg, U)

    @staticmethod
    @once_differentiable
    def backward(ctx, gz, glam, gnu, *_unused):
        # K [vz; vlam; vnu_r] = [gz; glam_S; U' gnu] (K is symmetric), vnu = U vnu_r, then as in
        # the enumeration paths: dp = -vz, dQ = -sym(vz z'), dG = -(lam vz' + vlam z'),
        # dh = vlam, dA = -(nu vz' + vnu z'), db = vnu.
        Q, G, z, lam, nu, active, Ar, fill, reg, U = ctx.saved_tensors
        n, m, q = z.shape[1], lam.shape[1], nu.shape[1]
        K = _kkt(Q, G, Ar, active, fill, 0.0)
        LU = torch.linalg.lu_factor_ex(_kkt(Q, G, Ar, active, fill, reg))[:2]
        gnu_r = _mv(U.mT, gnu) if q else gnu
        v = _refined_solve(K, LU, torch.cat([gz, glam * active, gnu_r], 1))
        vz, vlam = v[:, :n], v[:, n:n + m] * active
        vnu = _mv(U, v[:, n + m:]) if q else v[:, n + m:]
        outer = lambda a, c: a[..., :, None] * c[..., None, :]  # noqa: E731
        gQ = -0.5 * (outer(vz, z) + outer(z, vz))
        gG = -(outer(lam, vz) + outer(vlam, z))
        gA = -(outer(nu, vz) + outer(vnu, z))
        return gQ, -vz, gG, vlam, gA, vnu, None
