"""The kernel path of :mod:`attclf.qp`: one compiled loop over the problems, on the CPU.

Batched tensor code pays ~5-10 us per operation whatever its size, and the enumeration of
:mod:`attclf.qp` takes ~100 operations, so on a CPU most of a batched call is overhead, and
the rest is memory traffic for candidate tableaus that are mostly never needed. Here each
problem is solved on its own, in registers and a small scratch tableau, by a loop that numba
compiles to machine code (once; the result is cached on disk next to this file).

It is the algorithm of the tensor path (:mod:`attclf.qp._tensor`), step for step with the same arithmetic:
Gauss-Jordan elimination of ``sym(Q)``, the row-normalised dual LCP ``[Mn | cn]``, principal
pivots over the subsets in the batched tree's order (by size, then lexicographic), the same
pivot, tie and acceptance tolerances. One difference, which changes no result: the search
stops at the first subset whose violation is within the tie tolerance, which is the node the
batched ``argmin`` picks too (the first minimum), so the rest are never computed. Tableaus
are kept by column, and a node's tableau only if it has children, with the columns its
descendants read (rows after its last one, and c). Arrays are batch first, float64.

:func:`forward` reports, per problem, whether it was solved (a status code);
:mod:`attclf.qp` then names the cause of any failure.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from attclf.interrupts import deferred_first_call

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; without it "auto" takes the tensor path
    numba = None  # type: ignore[assignment]  # the optional-import idiom: AVAILABLE says which

__all__ = ["AVAILABLE", "backward", "forward", "node_tables"]

AVAILABLE = numba is not None

# forward's status codes
SOLVED, NOT_FINITE, NOT_PD, NO_CANDIDATE, NOT_ACCURATE = 0, 1, 2, 3, 4
_TINY = 1e-300


@functools.lru_cache(maxsize=64)
def node_tables(m: int, kmax: int) -> tuple[np.ndarray, ...]:
    """The candidate tree of :func:`attclf.qp._tensor._tree` as flat tables, nodes in the same order.

    Returns ``parent (N,)`` (-1 for the root), ``pivot (N,)`` the row added to the parent's
    subset (-1 for the root), ``internal (N,)`` the node's slot among the nodes whose tableau
    is kept (-1 if it has no children), ``subset (N, kmax)`` the rows, padded with m, and
    ``active (N, m)`` bool, the rows as a mask.
    """
    sets: list[tuple[int, ...]] = [()]
    parent, pivot = [-1], [-1]
    start, level = 0, list(sets)  # the root, ()
    for _ in range(kmax):
        children: list[tuple[int, ...]] = []
        for a, s in enumerate(level):
            for j in range(s[-1] + 1 if s else 0, m):
                parent.append(start + a)
                pivot.append(j)
                children.append(s + (j,))
        start += len(level)
        sets += children
        level = children
    size = np.array([len(s) for s in sets])
    has_children = np.array([len(s) < kmax and (not s or s[-1] < m - 1) for s in sets])
    internal = np.where(has_children, np.cumsum(has_children) - 1, -1)
    subset = np.full((len(sets), kmax), m, dtype=np.int64)
    active = np.zeros((len(sets), m), dtype=bool)
    for i, s in enumerate(sets):
        subset[i, : size[i]] = s
        active[i, list(s)] = True
    return np.array(parent), np.array(pivot), internal.astype(np.int64), subset, active


def _forward(Q, p, G, h, parent, pivot, internal, subset, tol_pivot, tol_q, tol_tie, tol_accept, tol_residual,
             Qinv, Y, Mn, s, z, lam, best_node, status, residual):
    B, m, n = G.shape
    n_nodes, kmax = subset.shape
    n_internal = internal.max() + 1
    aug = np.empty((n, 2 * n + m + 1))
    U = np.empty((n, m + 1))
    W = np.empty((m, m + 1))
    cn = np.empty(m)
    T = np.empty((n_internal, m + 1, m))  # kept tableaus, by column
    basic = np.empty(m)
    best_basic = np.empty(m)
    dead = np.empty(n_nodes, dtype=np.bool_)
    for b in range(B):
        # [sym(Q) | I | G' | p] -> [I | Q^{-1} | Q^{-1} G' | Q^{-1} p]
        total = 0.0
        for i in range(n):
            for j in range(n):
                aug[i, j] = 0.5 * (Q[b, i, j] + Q[b, j, i])
                aug[i, n + j] = 1.0 if i == j else 0.0
            for k in range(m):
                aug[i, 2 * n + k] = G[b, k, i]
            aug[i, 2 * n + m] = p[b, i]
            for j in range(2 * n + m + 1):
                total += aug[i, j]
        for k in range(m):
            total += h[b, k]
        if not math.isfinite(total):
            status[b] = NOT_FINITE
            continue
        for i in range(n):
            for k in range(m + 1):
                U[i, k] = aug[i, 2 * n + k]
        pd = True
        for j in range(n):
            if not aug[j, j] > tol_q * abs(Q[b, j, j]):
                pd = False
                break
            piv = aug[j, j]
            for c in range(2 * n + m + 1):
                aug[j, c] = aug[j, c] / piv
            for i in range(n):
                a = aug[i, j]
                if i != j and a != 0.0:
                    for c in range(2 * n + m + 1):
                        aug[i, c] = aug[i, c] - a * aug[j, c]
        if not pd:
            status[b] = NOT_PD
            continue
        for i in range(n):
            for j in range(n):
                Qinv[b, i, j] = aug[i, n + j]
            for k in range(m):
                Y[b, i, k] = aug[i, 2 * n + k]

        # dual LCP: W = U'V summed over l in order, rows scaled to unit Q^{-1}-norm
        for i in range(m):
            for c in range(m + 1):
                acc = U[0, i] * aug[0, 2 * n + c]
                for l in range(1, n):
                    acc += U[l, i] * aug[l, 2 * n + c]
                W[i, c] = acc
        for i in range(m):
            s[b, i] = 1.0 / math.sqrt(W[i, i] if W[i, i] > 0 else 1.0)
        scale = 1.0
        for i in range(m):
            for j in range(m):
                Mn[b, i, j] = W[i, j] * (s[b, i] * s[b, j])
            cn[i] = (h[b, i] + W[i, m]) * s[b, i]
            scale = max(scale, abs(cn[i]) + 1.0)
        tie, accept = tol_tie * scale, tol_accept * scale

        # principal pivots over the tree; T[slot, c] is column c of a kept tableau
        viol = -cn[0]
        for i in range(m):
            viol = max(viol, -cn[i])
            best_basic[i] = cn[i]
        best, best_viol = 0, viol
        if viol > tie:
            for c in range(m):
                for i in range(m):
                    T[0, c, i] = Mn[b, i, c]
            for i in range(m):
                T[0, m, i] = cn[i]
            dead[:] = False
            for t in range(1, n_nodes):
                a = parent[t]
                if dead[a]:
                    dead[t] = True
                    continue
                j, pa = pivot[t], internal[a]
                piv = T[pa, j, j]
                if not piv > tol_pivot:  # dependent rows: the node and its subtree are out
                    dead[t] = True
                    continue
                r = T[pa, m, j] / piv
                for i in range(m):
                    basic[i] = T[pa, m, i] - T[pa, j, i] * r
                basic[j] = T[pa, m, j] - (piv + 1.0) * r
                viol = -basic[0]
                for i in range(1, m):
                    viol = max(viol, -basic[i])
                if viol < best_viol or viol <= tie:
                    best, best_viol = t, viol
                    for i in range(m):
                        best_basic[i] = basic[i]
                    if viol <= tie:
                        break
                slot = internal[t]
                if slot >= 0:
                    for c in range(j + 1, m):
                        rc = T[pa, c, j] / piv
                        for i in range(m):
                            T[slot, c, i] = T[pa, c, i] - T[pa, j, i] * rc
                        T[slot, c, j] = T[pa, c, j] - (piv + 1.0) * rc
                    for i in range(m):
                        T[slot, m, i] = basic[i]
        if not best_viol <= accept:
            status[b] = NO_CANDIDATE
            continue
        status[b] = SOLVED
        best_node[b] = best
        for i in range(m):
            lam[b, i] = 0.0
        for a in range(kmax):
            i = subset[best, a]
            if i < m:
                lam[b, i] = best_basic[i] * s[b, i]
        for l in range(n):
            acc = aug[l, 2 * n + m]
            for i in range(m):
                acc += Y[b, l, i] * lam[b, i]
            z[b, l] = -acc
        residual[b] = _residual(Q[b], p[b], G[b], h[b], z[b], lam[b])
        if not residual[b] <= tol_residual:
            status[b] = NOT_ACCURATE


def _residual(Q, p, G, h, z, lam):
    """:func:`attclf.qp._checks.kkt_residual` of one problem (with ``sym(Q)``)."""
    m, n = G.shape
    z_inf = 0.0
    for j in range(n):
        z_inf = max(z_inf, abs(z[j]))
    c = _TINY
    stat = 0.0
    for j in range(n):
        acc, mag = p[j], abs(p[j])
        for k in range(n):
            q = 0.5 * (Q[j, k] + Q[k, j])
            acc += q * z[k]
            mag += abs(q * z[k])
        for i in range(m):
            acc += G[i, j] * lam[i]
            mag += abs(G[i, j] * lam[i])
        stat = max(stat, abs(acc))
        c = max(c, mag)
    res = stat / c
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
    return res


def _backward(Qinv, Y, Mn, s, z, lam, best_node, subset, gz, glam, gQ, gp, gG, gh):
    B, n, m = Y.shape
    kmax = subset.shape[1]
    A = np.empty((kmax, kmax + 1))
    rows = np.empty(kmax, dtype=np.int64)
    v = np.empty(m)
    vz = np.empty(n)
    for b in range(B):
        k = 0
        for a in range(kmax):
            i = subset[best_node[b], a]
            if i < m:
                rows[k] = i
                k += 1
        for ia in range(k):
            i = rows[ia]
            for ib in range(k):
                A[ia, ib] = Mn[b, i, rows[ib]]
            acc = 0.0
            for l in range(n):
                acc += Y[b, l, i] * gz[b, l]
            A[ia, k] = (acc - glam[b, i]) * s[b, i]
        for j in range(k):
            piv = A[j, j]
            for c in range(k + 1):
                A[j, c] = A[j, c] / piv
            for i in range(k):
                if i != j:
                    a = A[i, j]
                    for c in range(k + 1):
                        A[i, c] = A[i, c] - a * A[j, c]
        for i in range(m):
            v[i] = 0.0
        for ia in range(k):
            v[rows[ia]] = A[ia, k] * s[b, rows[ia]]
        for l in range(n):
            acc = 0.0
            for j in range(n):
                acc += Qinv[b, l, j] * gz[b, j]
            for i in range(m):
                acc -= Y[b, l, i] * v[i]
            vz[l] = acc
        for i in range(n):
            gp[b, i] = -vz[i]
            for j in range(n):
                gQ[b, i, j] = -0.5 * (vz[i] * z[b, j] + vz[j] * z[b, i])
        for i in range(m):
            gh[b, i] = v[i]
            for j in range(n):
                gG[b, i, j] = -(lam[b, i] * vz[j] + v[i] * z[b, j])


if AVAILABLE:
    _residual = numba.njit(cache=True, nogil=True)(_residual)
    # The entry points Python calls: a Ctrl-C while numba compiles them would be lost.
    _forward = deferred_first_call(numba.njit(cache=True, nogil=True)(_forward))
    _backward = deferred_first_call(numba.njit(cache=True, nogil=True)(_backward))


def forward(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray, tol: tuple[float, float, float, float, float]) -> tuple:
    """Solve every problem of a batch.

    Args:
        Q ``(B, n, n)``, p ``(B, n)``, G ``(B, m, n)``, h ``(B, m)``: float64, C-contiguous.
        tol: ``QPTolerances.kernel_args()``: the pivot, Q-pivot, tie, acceptance and residual
            tolerances.

    Returns:
        ``Qinv (B, n, n)``, ``Y = Q^{-1} G' (B, n, m)``, ``Mn (B, m, m)``, ``s (B, m)``,
        ``z (B, n)``, ``lam (B, m)``, ``best (B,)`` the chosen node of the tree,
        ``status (B,)`` (0 solved, 1 non-finite input, 2 Q not positive definite, 3 no
        candidate passed the KKT check, 4 the solution failed the absolute KKT check) and
        ``residual (B,)`` (the relative KKT residual; undefined for status 1-3). Entries of
        unsolved problems are undefined.
    """
    B, m, n = G.shape
    parent, pivot, internal, subset, _ = node_tables(m, min(m, n))
    out = (np.empty((B, n, n)), np.empty((B, n, m)), np.empty((B, m, m)), np.empty((B, m)), np.empty((B, n)),
           np.empty((B, m)), np.zeros(B, dtype=np.int64), np.empty(B, dtype=np.int8), np.full(B, np.inf))
    _forward(Q, p, G, h, parent, pivot, internal, subset, *tol, *out)
    return out


def backward(Qinv, Y, Mn, s, z, lam, best, gz: np.ndarray, glam: np.ndarray) -> tuple[np.ndarray, ...]:
    """Gradients ``(dQ (B, n, n), dp (B, n), dG (B, m, n), dh (B, m))`` from ``dz (B, n)`` and
    ``dlam (B, m)``, by the implicit differentiation of the tensor path's backward pass."""
    B, n, m = Y.shape
    subset = node_tables(m, min(m, n))[3]
    out = (np.empty((B, n, n)), np.empty((B, n)), np.empty((B, m, n)), np.empty((B, m)))
    _backward(Qinv, Y, Mn, s, z, lam, best, subset, gz, glam, *out)
    return out
