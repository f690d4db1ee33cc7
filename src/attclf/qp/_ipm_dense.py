"""Dense kernels of the compiled interior-point loop (:mod:`attclf.qp._ipm_kernel`): LU with
partial pivoting, its solve, and the relative KKT residual of one problem. Plain loops that
numba compiles (cached next to this file); float64 arrays.
"""

from __future__ import annotations

import math

try:
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover - numba is a dependency
    AVAILABLE = False

__all__ = ["lu", "lu_solve", "residual"]

_TINY = 1e-300


def lu(K, piv):
    """In-place LU factorisation with partial pivoting; False if a pivot is zero or not finite."""
    k = K.shape[0]
    for j in range(k):
        r, big = j, abs(K[j, j])
        for i in range(j + 1, k):
            if abs(K[i, j]) > big:
                r, big = i, abs(K[i, j])
        piv[j] = r
        if not (big > 0.0) or not math.isfinite(big):
            return False
        if r != j:
            for c in range(k):
                K[j, c], K[r, c] = K[r, c], K[j, c]
        d = K[j, j]
        for i in range(j + 1, k):
            f = K[i, j] / d
            K[i, j] = f
            if f != 0.0:
                for c in range(j + 1, k):
                    K[i, c] -= f * K[j, c]
    return True


def lu_solve(LU, piv, x):
    """``x <- K^{-1} x`` from :func:`lu`'s factors."""
    k = LU.shape[0]
    for j in range(k):
        r = piv[j]
        if r != j:
            x[j], x[r] = x[r], x[j]
    for i in range(k):
        acc = x[i]
        for c in range(i):
            acc -= LU[i, c] * x[c]
        x[i] = acc
    for i in range(k - 1, -1, -1):
        acc = x[i]
        for c in range(i + 1, k):
            acc -= LU[i, c] * x[c]
        x[i] = acc / LU[i, i]


def residual(Q, p, G, h, A, b, z, lam, nu):
    """:func:`attclf.qp._checks.kkt_residual` of one problem (Q symmetric)."""
    m, n = G.shape
    q = A.shape[0]
    z_inf = 0.0
    for j in range(n):
        z_inf = max(z_inf, abs(z[j]))
    c = _TINY
    stat = 0.0
    for j in range(n):
        acc, mag = p[j], abs(p[j])
        for k in range(n):
            acc += Q[j, k] * z[k]
            mag += abs(Q[j, k]) * abs(z[k])
        for i in range(m):
            acc += G[i, j] * lam[i]
            mag += abs(G[i, j]) * abs(lam[i])
        for i in range(q):
            acc += A[i, j] * nu[i]
            mag += abs(A[i, j]) * abs(nu[i])
        stat = max(stat, abs(acc))
        c = max(c, mag)
    res = stat / c
    for i in range(q):
        az, a1 = 0.0, 0.0
        for j in range(n):
            az += A[i, j] * z[j]
            a1 += abs(A[i, j])
        res = max(res, abs(az - b[i]) / max(abs(b[i]) + a1 * z_inf, _TINY))
    for i in range(m):
        gz, g1, g_inf = 0.0, 0.0, 0.0
        for j in range(n):
            gz += G[i, j] * z[j]
            g1 += abs(G[i, j])
            g_inf = max(g_inf, abs(G[i, j]))
        row = max(abs(h[i]) + g1 * z_inf, _TINY)
        slack = h[i] - gz
        res = max(res, max(-slack, 0.0) / row)
        res = max(res, max(-lam[i], 0.0) * g_inf / c)
        res = max(res, min(abs(lam[i]) * g_inf / c, abs(slack) / row))
    if not math.isfinite(res):
        return math.inf
    return res


if AVAILABLE:
    lu = numba.njit(cache=True, nogil=True)(lu)
    lu_solve = numba.njit(cache=True, nogil=True)(lu_solve)
    residual = numba.njit(cache=True, nogil=True)(residual)
