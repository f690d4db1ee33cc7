"""The interior-point path's forward pass as one compiled loop over the problems (CPU, numba).

The algorithm of :mod:`attclf.qp._ipm`, stage for stage and with its constants (Mehrotra
iterations on the regularised Newton system, then the polish over the ranked active-set
candidates and the primal-dual active-set corrections, the best point by relative KKT
residual), for one problem at a time in small scratch arrays: a batched torch iteration pays
~5-10 us per op whatever its size, ~40 ops an iteration, while a problem with n = 10, m = 20
needs a few thousand flops. The equality rows arrive reduced (:func:`attclf.qp._ipm.reduce_equalities`).
Arrays are batch first, float64, C-contiguous.
"""

from __future__ import annotations

import math

import numpy as np

from attclf.interrupts import deferred_first_call

try:
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover - numba is a dependency; without it the torch iteration runs
    AVAILABLE = False

from attclf.qp._ipm_dense import lu as _lu
from attclf.qp._ipm_dense import lu_solve as _lu_solve
from attclf.qp._ipm_dense import residual as _residual

__all__ = ["AVAILABLE", "forward"]

_TINY = 1e-300


def _newton(Q, G, A, D, fill, reg, K):
    """``K = [[Q + G' D G + reg I, A'], [A, diag(fill) - reg diag(1 - fill)]]``."""
    m, n = G.shape
    q = A.shape[0]
    K[:, :] = 0.0
    for j in range(n):
        for k in range(n):
            acc = Q[j, k]
            for i in range(m):
                acc += G[i, j] * D[i] * G[i, k]
            K[j, k] = acc
        K[j, j] += reg
    for i in range(q):
        for j in range(n):
            K[n + i, j] = A[i, j]
            K[j, n + i] = A[i, j]
        K[n + i, n + i] = fill[i] - reg * (1.0 - fill[i])


def _iterate(Q, p, G, h, A, b, fill, reg, scale_d, scale_p, tol, max_iter, step_frac, mu_frac, split_pow,
             z, s, lam, nu):
    """Mehrotra predictor-corrector iterations of :func:`attclf.qp._ipm._iterate`, into z, s, lam, nu."""
    m, n = G.shape
    q = A.shape[0]
    k = n + q
    K = np.empty((k, k))
    piv = np.empty(k, dtype=np.int64)
    x = np.empty(k)
    D = np.ones(m)
    _newton(Q, G, A, D, fill, reg, K)
    ok = _lu(K, piv)
    for j in range(n):
        acc = -p[j]
        for i in range(m):
            acc += G[i, j] * h[i]
        x[j] = acc
    for i in range(q):
        x[n + i] = b[i]
    if ok:
        _lu_solve(K, piv, x)
    else:
        x[:] = 0.0
    z[:] = x[:n]
    nu[:] = x[n:]
    smin = math.inf
    for i in range(m):
        acc = h[i]
        for j in range(n):
            acc -= G[i, j] * z[j]
        s[i] = acc
        smin = min(smin, acc)
    shift = max(1.0 - smin, 0.0)
    for i in range(m):
        s[i] += shift
        lam[i] = 1.0
    r_d, r_p, r_e = np.empty(n), np.empty(m), np.empty(q)
    dz, ds, dlam, dnu = np.empty(n), np.empty(m), np.empty(m), np.empty(q)
    ds_a, dlam_a, r_c = np.empty(m), np.empty(m), np.empty(m)
    for _ in range(max_iter):
        rd_max, rp_max, re_max = 0.0, 0.0, 0.0
        for j in range(n):
            acc = p[j]
            for c in range(n):
                acc += Q[j, c] * z[c]
            for i in range(m):
                acc += G[i, j] * lam[i]
            for i in range(q):
                acc += A[i, j] * nu[i]
            r_d[j] = acc
            rd_max = max(rd_max, abs(acc))
        mu, split = 0.0, 0.0
        for i in range(m):
            acc = s[i] - h[i]
            for j in range(n):
                acc += G[i, j] * z[j]
            r_p[i] = acc
            rp_max = max(rp_max, abs(acc))
            mu += s[i] * lam[i]
            split = max(split, min(s[i] / scale_p, lam[i] / scale_d))
        mu /= m
        for i in range(q):
            acc = -b[i]
            for j in range(n):
                acc += A[i, j] * z[j]
            r_e[i] = acc
            re_max = max(re_max, abs(acc))
        if (rd_max <= tol * scale_d and rp_max <= tol * scale_p and re_max <= tol * scale_p
                and mu <= mu_frac * tol * scale_d * scale_p and split <= tol ** split_pow):
            return
        if mu <= tol * tol * scale_d * scale_p:
            return
        for i in range(m):
            D[i] = lam[i] / s[i]
        _newton(Q, G, A, D, fill, reg, K)
        if not _lu(K, piv):
            return
        sigma_mu = 0.0
        for corrector in range(2):
            for i in range(m):
                r_c[i] = s[i] * lam[i] if corrector == 0 else s[i] * lam[i] + ds_a[i] * dlam_a[i] - sigma_mu
            for j in range(n):
                acc = -r_d[j]
                for i in range(m):
                    acc -= G[i, j] * (-r_c[i] + lam[i] * r_p[i]) / s[i]
                x[j] = acc
            for i in range(q):
                x[n + i] = -r_e[i]
            _lu_solve(K, piv, x)
            for j in range(n):
                dz[j] = x[j]
            for i in range(q):
                dnu[i] = x[n + i]
            a = 1.0
            for i in range(m):
                acc = -r_p[i]
                for j in range(n):
                    acc -= G[i, j] * dz[j]
                ds[i] = acc
                dlam[i] = (-r_c[i] - lam[i] * acc) / s[i]
                if ds[i] < 0:
                    a = min(a, -s[i] / ds[i])
                if dlam[i] < 0:
                    a = min(a, -lam[i] / dlam[i])
            if corrector == 0:
                mu_aff = 0.0
                for i in range(m):
                    ds_a[i], dlam_a[i] = ds[i], dlam[i]
                    mu_aff += (s[i] + a * ds[i]) * (lam[i] + a * dlam[i])
                mu_aff /= m
                sigma = min(max(mu_aff / max(mu, _TINY), 0.0), 1.0) ** 3
                sigma_mu = sigma * mu
        a *= step_frac
        finite = True
        for j in range(n):
            finite = finite and math.isfinite(a * dz[j])
        for i in range(m):
            finite = finite and math.isfinite(a * ds[i]) and math.isfinite(a * dlam[i])
        for i in range(q):
            finite = finite and math.isfinite(a * dnu[i])
        if not finite:
            return
        for j in range(n):
            z[j] += a * dz[j]
        for i in range(m):
            s[i] += a * ds[i]
            lam[i] += a * dlam[i]
        for i in range(q):
            nu[i] += a * dnu[i]


def _kkt(Q, G, A, active, fill, reg, K):
    """:func:`attclf.qp._ipm._kkt` of one problem into K."""
    m, n = G.shape
    q = A.shape[0]
    K[:, :] = 0.0
    for j in range(n):
        for c in range(n):
            K[j, c] = Q[j, c]
        K[j, j] += reg
    for i in range(m):
        if active[i]:
            for j in range(n):
                K[n + i, j] = G[i, j]
                K[j, n + i] = G[i, j]
            K[n + i, n + i] = -reg
        else:
            K[n + i, n + i] = 1.0
    for i in range(q):
        for j in range(n):
            K[n + m + i, j] = A[i, j]
            K[j, n + m + i] = A[i, j]
        K[n + m + i, n + m + i] = fill[i] - reg * (1.0 - fill[i])


def _polish_solve(Q, p, G, h, A, b, active, fill, reg, refine, K, LU, piv, x, r):
    """The refined solve of the KKT system of ``active`` into x; False if singular."""
    m, n = G.shape
    q = A.shape[0]
    k = n + m + q
    _kkt(Q, G, A, active, fill, 0.0, K)
    _kkt(Q, G, A, active, fill, reg, LU)
    if not _lu(LU, piv):
        return False
    rhs = np.empty(k)
    for j in range(n):
        rhs[j] = -p[j]
    for i in range(m):
        rhs[n + i] = h[i] if active[i] else 0.0
    for i in range(q):
        rhs[n + m + i] = b[i]
    x[:] = rhs
    _lu_solve(LU, piv, x)
    for _ in range(refine):
        for a in range(k):
            acc = rhs[a]
            for c in range(k):
                acc -= K[a, c] * x[c]
            r[a] = acc
        _lu_solve(LU, piv, r)
        for a in range(k):
            x[a] += r[a]
    for a in range(k):
        if not math.isfinite(x[a]):
            return False
    for i in range(m):
        if not active[i]:
            x[n + i] = 0.0
    return True


def _one(Q, p, G, h, A, b, fill, reg, tol, residual_tol, max_iter, step_frac, mu_frac, split_pow, refine, polish,
         z, lam, nu, active_out):
    """Solve one problem; returns (polished, residual)."""
    m, n = G.shape
    q = A.shape[0]
    scale_d, scale_p = 1.0, 1.0
    for j in range(n):
        scale_d = max(scale_d, 1 + abs(p[j]))
        for jj in range(n):
            scale_d = max(scale_d, 1 + abs(Q[j, jj]))
    for i in range(m):
        scale_p = max(scale_p, 1 + abs(h[i]))
    for i in range(q):
        scale_p = max(scale_p, 1 + abs(b[i]))
    s = np.empty(m)
    _iterate(Q, p, G, h, A, b, fill, reg, scale_d, scale_p, tol, max_iter, step_frac, mu_frac, split_pow,
             z, s, lam, nu)
    best = _residual(Q, p, G, h, A, b, z, lam, nu)
    polished = False
    active_out[:] = False
    # candidates: rows ranked by lam |g|^2 / s, cut at the three largest gaps (at most n rows),
    # and the rows with lam > s in relative units
    score = np.empty(m)
    z_inf, g_inf, row = 0.0, np.empty(m), np.empty(m)
    for j in range(n):
        z_inf = max(z_inf, abs(z[j]))
    for i in range(m):
        g2, g1, gi = 0.0, 0.0, 0.0
        for j in range(n):
            g2 += G[i, j] * G[i, j]
            g1 += abs(G[i, j])
            gi = max(gi, abs(G[i, j]))
        g_inf[i] = gi
        row[i] = abs(h[i]) + g1 * z_inf
        score[i] = (math.log(max(lam[i], _TINY)) - math.log(max(s[i], _TINY)) + math.log(max(g2, _TINY))
                    if g2 > 0 else -math.inf)
    order = np.argsort(-score, kind="mergesort")
    rank = np.empty(m, dtype=np.int64)
    for r_ in range(m):
        rank[order[r_]] = r_
    gaps = np.full(max(m - 1, 0), -math.inf)
    for r_ in range(min(m - 1, n)):
        gap = score[order[r_]] - score[order[r_ + 1]]
        gaps[r_] = gap if not math.isnan(gap) else 0.0
    n_top = min(3, m - 1)
    tries = np.zeros((n_top + 1, m), dtype=np.bool_)
    gap_order = np.argsort(-gaps, kind="mergesort")
    for t in range(n_top):
        cut = gap_order[t]
        for i in range(m):
            tries[t, i] = rank[i] <= cut
    for i in range(m):
        tries[n_top, i] = lam[i] * g_inf[i] / scale_d > s[i] / max(row[i], _TINY)
    k = n + m + q
    K, LU = np.empty((k, k)), np.empty((k, k))
    piv = np.empty(k, dtype=np.int64)
    x, r = np.empty(k), np.empty(k)
    active = np.empty(m, dtype=np.bool_)
    lp = np.empty(m)
    for it in range(n_top + 1 + polish):
        if it <= n_top:
            active[:] = tries[it]
        ok = _polish_solve(Q, p, G, h, A, b, active, fill, reg, refine, K, LU, piv, x, r)
        if ok:
            for i in range(m):
                lp[i] = x[n + i]
            res = _residual(Q, p, G, h, A, b, x[:n], lp, x[n + m:])
            if res < best:
                best, polished = res, True
                z[:] = x[:n]
                lam[:] = lp
                nu[:] = x[n + m:]
                active_out[:] = active
            if best <= residual_tol:
                break
        if it >= n_top:
            if not ok:
                active[:] = active_out
                continue
            zl = x[:n]
            c, zi = _TINY, 0.0
            for j in range(n):
                acc = abs(p[j])
                for cc in range(n):
                    acc += abs(Q[j, cc]) * abs(zl[cc])
                c = max(c, acc)
                zi = max(zi, abs(zl[j]))
            for i in range(m):
                gz, g1 = 0.0, 0.0
                for j in range(n):
                    gz += G[i, j] * zl[j]
                    g1 += abs(G[i, j])
                rowp = max(abs(h[i]) + g1 * zi, _TINY)
                active[i] = lp[i] * g_inf[i] / c - (h[i] - gz) / rowp > 0
    return polished, best


def _forward(Q, p, G, h, A, b, fill, U, A0, b0, reg_rel, tol, residual_tol, max_iter, step_frac, mu_frac, split_pow,
             refine, polish, z, lam, nu, active, polished, residual):
    B, m, n = G.shape
    q, q0 = A.shape[1], A0.shape[1]
    nu_r = np.empty(q)
    for i in range(B):
        size = 0.0  # the regularisation's scale: the largest entry of Q, G, A
        for j in range(n):
            for c in range(n):
                size = max(size, abs(Q[i, j, c]))
        for r in range(m):
            for j in range(n):
                size = max(size, abs(G[i, r, j]))
        for r in range(q):
            for j in range(n):
                size = max(size, abs(A[i, r, j]))
        polished[i], res = _one(Q[i], p[i], G[i], h[i], A[i], b[i], fill[i], reg_rel * (1 + size), tol, residual_tol,
                                max_iter, step_frac, mu_frac, split_pow, refine, polish, z[i], lam[i], nu_r, active[i])
        if q0:  # multipliers of the given rows, nu = U nu_r, and the residual in those rows
            for r in range(q0):
                acc = 0.0
                for c in range(q):
                    acc += U[i, r, c] * nu_r[c]
                nu[i, r] = acc
            res = _residual(Q[i], p[i], G[i], h[i], A0[i], b0[i], z[i], lam[i], nu[i])
        residual[i] = res


if AVAILABLE:
    _newton = numba.njit(cache=True, nogil=True)(_newton)
    _iterate = numba.njit(cache=True, nogil=True)(_iterate)
    _kkt = numba.njit(cache=True, nogil=True)(_kkt)
    _polish_solve = numba.njit(cache=True, nogil=True)(_polish_solve)
    _one = numba.njit(cache=True, nogil=True)(_one)
    # The entry point Python calls: a Ctrl-C while numba compiles it would be lost.
    _forward = deferred_first_call(numba.njit(cache=True, nogil=True)(_forward))


def forward(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray, A: np.ndarray, b: np.ndarray,
            fill: np.ndarray, U: np.ndarray, A0: np.ndarray, b0: np.ndarray, consts: tuple) -> tuple[np.ndarray, ...]:
    """Solve every problem: ``Q (B,n,n)`` symmetric, ``p (B,n)``, ``G (B,m,n)``, ``h (B,m)``, the
    reduced equality rows ``A (B,k,n)``, ``b (B,k)``, ``fill (B,k)`` (1 on dropped rows), the map
    ``U (B,q,k)`` back to the given rows ``A0 (B,q,n)``, ``b0 (B,q)`` and ``consts`` =
    (regularisation, ipm tolerance, residual tolerance, max iterations, step fraction, mu
    fraction, split power, refinement steps, polish corrections) -> ``z (B,n)``, ``lam (B,m)``,
    ``nu (B,q)``, ``active (B,m)`` bool, ``polished (B,)`` bool and ``residual (B,)`` (the relative
    KKT residual, :func:`attclf.qp._checks.kkt_residual`). All float64 and C-contiguous."""
    B, m, n = G.shape
    q0 = A0.shape[1]
    out = (np.zeros((B, n)), np.zeros((B, m)), np.zeros((B, q0)), np.zeros((B, m), dtype=np.bool_),
           np.zeros(B, dtype=np.bool_), np.full(B, np.inf))
    _forward(Q, p, G, h, A, b, fill, U, A0, b0, *consts, *out)  # type: ignore[call-arg]
    return out
