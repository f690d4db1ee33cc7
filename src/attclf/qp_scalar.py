"""The batch-1 path of :mod:`attclf.qp` in plain Python floats.

A control step solves one QP of a few dozen numbers. Every NumPy call costs ~1 us and every
torch call ~5-10 us of overhead whatever the size, against ~50 ns for an operation on a
Python float, so at batch 1 the batched code's ~140 array ops cost more than the whole
arithmetic done on floats. This module runs the same algorithm with the same arithmetic:
Gauss-Jordan elimination of ``sym(Q)``, the row-normalised dual LCP ``[Mn | cn]``, principal
pivots over the subsets in the batched tree's order (by size, then lexicographic), the same
pivot, tie and acceptance tolerances. One difference, which changes no result: the search
stops at the first subset whose violation is within the tie tolerance, which is the node the
batched ``argmin`` picks too (the first minimum), so the rest need not be computed.

Inputs are nested lists (one problem, unbatched); :mod:`attclf.qp` converts tensors and
falls back to its batched path (which diagnoses the failure) whenever :func:`forward` returns
None: non-finite input, Q not positive definite, or no subset passing the KKT check.
"""

from __future__ import annotations

import math
from typing import NamedTuple

Matrix = list[list[float]]


class Tolerances(NamedTuple):
    """The relative tolerances of :mod:`attclf.qp` (see the constants there)."""

    pivot: float
    q_pivot: float
    tie: float
    accept: float


class ScalarSolution(NamedTuple):
    """One solved QP and what its backward pass needs.

    Attributes:
        z: ``(n,)`` minimiser.
        lam: ``(m,)`` multipliers, zero off S.
        subset: the rows of the active set S, increasing.
        Qinv: ``(n, n)`` inverse of ``sym(Q)``.
        Y: ``(n, m)`` ``Q^{-1} G'``.
        Mn: ``(m, m)`` row-normalised ``G Q^{-1} G'``.
        s: ``(m,)`` row scales (``Mn = diag(s) G Q^{-1} G' diag(s)``).
    """

    z: list[float]
    lam: list[float]
    subset: tuple[int, ...]
    Qinv: Matrix
    Y: Matrix
    Mn: Matrix
    s: list[float]


def forward(Q: Matrix, p: list[float], G: Matrix, h: list[float], tol: Tolerances) -> ScalarSolution | None:
    """Solve ``min 0.5 z'Qz + p'z  s.t.  G z <= h`` for one problem, or return None.

    Args:
        Q: ``(n, n)``; p: ``(n,)``; G: ``(m, n)``; h: ``(m,)``, as lists of floats.
        tol: the solver's tolerances.
    """
    n, m = len(p), len(h)
    # [sym(Q) | I | G' | p] -> [I | Q^{-1} | Q^{-1} G' | Q^{-1} p]
    aug = [[0.5 * (Q[i][j] + Q[j][i]) for j in range(n)] + [float(i == j) for j in range(n)]
           + [G[k][i] for k in range(m)] + [p[i]] for i in range(n)]
    if not (math.isfinite(sum(map(sum, aug))) and math.isfinite(sum(h))):
        return None
    U = [row[2 * n:] for row in aug]
    min_pivot = [tol.q_pivot * abs(aug[j][j]) for j in range(n)]
    for j in range(n):
        piv = aug[j][j]
        if not piv > min_pivot[j]:
            return None
        r = [x / piv for x in aug[j]]
        for i in range(n):
            a = aug[i][j]
            if i != j and a != 0.0:
                aug[i] = [x - a * y for x, y in zip(aug[i], r)]
        aug[j] = r
    Qinv = [row[n:2 * n] for row in aug]
    V = [row[2 * n:] for row in aug]  # (n, m + 1)

    Mn, cn, s = _normalised_lcp(U, V, h)
    found = _enumerate(Mn, cn, min(m, n), tol)
    if found is None:
        return None
    subset, column = found
    lam = [0.0] * m
    for i in subset:
        lam[i] = column[i] * s[i]
    z = [-(V[l][m] + sum(V[l][i] * lam[i] for i in range(m))) for l in range(n)]
    return ScalarSolution(z, lam, subset, Qinv, [row[:m] for row in V], Mn, s)


def _normalised_lcp(U: Matrix, V: Matrix, h: list[float]) -> tuple[Matrix, list[float], list[float]]:
    """``Mn (m, m)``, ``cn (m,)`` and the row scales ``s (m,)`` from ``U = [G' | p]`` and
    ``V = Q^{-1} U`` (both ``(n, m + 1)``): ``W = U'V`` summed over l in order, as the
    batched path does."""
    m = len(h)
    W = []
    for i in range(m):
        row = [U[0][i] * x for x in V[0]]
        for Ul, Vl in zip(U[1:], V[1:]):
            a = Ul[i]
            if a != 0.0:  # box rows are sparse; adding 0 * x changes nothing
                row = [w + a * x for w, x in zip(row, Vl)]
        W.append(row)
    s = [1.0 / math.sqrt(W[i][i] if W[i][i] > 0 else 1.0) for i in range(m)]
    Mn = [[w * (si * sj) for w, sj in zip(row, s)] for row, si in zip(W, s)]
    cn = [(hi + row[m]) * si for hi, row, si in zip(h, W, s)]
    return Mn, cn, s


def _enumerate(Mn: Matrix, cn: list[float], kmax: int, tol: Tolerances) -> tuple[tuple[int, ...], list[float]] | None:
    """Principal pivoting of ``[Mn | cn]`` over the subsets of at most ``kmax`` rows.

    Tableaus are kept as columns. A node ``S + {j}`` is checked through its basic-solution
    column alone (``m`` operations from two columns of S's tableau); its own tableau is built
    only if it can have children, and only with the columns of rows after j (the only ones
    its descendants read) and the last one. The arithmetic is the batched path's.

    Returns the chosen subset S and its basic solution column (``lam_S`` on S, ``w`` off S,
    both in normalised rows), or None if no subset passes the acceptance tolerance.
    """
    m = len(cn)
    scale = max(map(abs, cn)) + 1
    tie, accept = tol.tie * scale, tol.accept * scale
    best_viol, best = -min(cn), ((), cn)
    if best_viol <= tie:
        return best if best_viol <= accept else None
    tableaus: dict[tuple[int, ...], list] = {(): [list(col) for col in zip(*Mn)] + [cn]}
    level: list[tuple[int, ...]] = [()]
    for k in range(kmax):
        children = []
        for S in level:
            T = tableaus.pop(S)
            last = T[m]
            for j in range(S[-1] + 1 if S else 0, m):
                Tj = T[j]
                piv = Tj[j]
                if not piv > tol.pivot:  # dependent rows: the node and its subtree are out
                    continue
                child = S + (j,)
                basic = _pivoted(last, Tj, j, piv)
                viol = -min(basic)
                if viol <= tie:
                    return (child, basic) if viol <= accept else None
                if viol < best_viol:
                    best_viol, best = viol, (child, basic)
                if k < kmax - 1 and j < m - 1:
                    tableaus[child] = [None] * (j + 1) + [_pivoted(T[c], Tj, j, piv) for c in range(j + 1, m)] + [basic]
                    children.append(child)
        level = children
    return best if best_viol <= accept else None


def _pivoted(Tc: list[float], Tj: list[float], j: int, piv: float) -> list[float]:
    """Column ``Tc`` of a tableau after pivoting on row j (``Tj``: its column j, ``piv = Tj[j]``)."""
    r = Tc[j] / piv
    col = [a - b * r for a, b in zip(Tc, Tj)]
    col[j] = Tc[j] - (piv + 1) * r  # the pivot row swaps w_j and lam_j
    return col


def backward(sol: ScalarSolution, gz: list[float], glam: list[float]) -> tuple[Matrix, list[float], Matrix, list[float]]:
    """Gradients ``(dQ (n, n), dp (n,), dG (m, n), dh (m,))`` from ``dz (n,)``, ``dlam (m,)``.

    Implicit differentiation of the KKT system of S, exactly as the batched backward:
    ``Mn_SS v_S = s_S (G_S Q^{-1} dz - dlam_S)``, ``v = s v``, ``vz = Q^{-1} dz - Y v``.
    """
    z, lam, S, Qinv, Y, Mn, s = sol
    n, m, k = len(z), len(lam), len(S)
    A = [[Mn[a][b] for b in S] + [(sum(Y[l][a] * gz[l] for l in range(n)) - glam[a]) * s[a]] for a in S]
    for j in range(k):
        r = [x / A[j][j] for x in A[j]]
        for i in range(k):
            if i != j:
                a = A[i][j]
                A[i] = [x - a * y for x, y in zip(A[i], r)]
        A[j] = r
    v = [0.0] * m
    for ia, a in enumerate(S):
        v[a] = A[ia][k] * s[a]
    vz = [sum(Qinv[l][j] * gz[j] for j in range(n)) - sum(Y[l][i] * v[i] for i in range(m)) for l in range(n)]
    gQ = [[-0.5 * (vz[i] * z[j] + vz[j] * z[i]) for j in range(n)] for i in range(n)]
    gG = [[-(lam[i] * vz[j] + v[i] * z[j]) for j in range(n)] for i in range(m)]
    return gQ, [-x for x in vz], gG, v
