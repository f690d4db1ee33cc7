"""The tensor path of :mod:`attclf.qp`: the enumeration solve as batched torch ops.

Runs on any device, over the whole batch at once, in float64 in a "batch last" layout
``(rows, cols, B)`` that keeps every elementwise op contiguous. :func:`tensor_solve` is pure
tensor ops with no host synchronisation and no data-dependent Python branches, so it traces
(``torch.export``, ``torch.onnx.export``) and runs under ``torch.func``; it reports per
problem whether it was solved instead of raising. The algorithm (the module docstring of
:mod:`attclf.qp` describes it) is the one of :mod:`attclf.qp._kernel`, step for step.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable
from torch.utils._python_dispatch import _disable_current_modes

from attclf.qp import _kernel
from attclf.qp._checks import kkt_residual
from attclf.qp._inputs import broadcast, check_candidate_count
from attclf.qp._tolerances import DEFAULT_TOLERANCES, QPTolerances

__all__ = ["CHUNK", "backward", "solve", "tensor_solve"]

# problems per chunk of an eager call (the bound on the path's working memory)
CHUNK = 1 << 16

# status codes, shared with the kernel
SOLVED, NOT_FINITE, NOT_PD, NO_CANDIDATE, NOT_ACCURATE = (_kernel.SOLVED, _kernel.NOT_FINITE, _kernel.NOT_PD,
                                                         _kernel.NO_CANDIDATE, _kernel.NOT_ACCURATE)


def tensor_solve(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, *,
                 tolerances: QPTolerances = DEFAULT_TOLERANCES) -> tuple[Tensor, Tensor]:
    """Solve ``min 0.5 z'Qz + p'z  s.t.  G z <= h`` in pure tensor ops: ``(z, ok)``.

    No host synchronisation and no data-dependent Python control flow: traceable by
    ``torch.export`` and ``torch.onnx.export`` (dynamo and TorchScript-based), differentiable
    (w.r.t. Q, p, G, h, by implicit differentiation of the KKT system of the chosen active set).
    Shapes and broadcasting as :func:`attclf.qp.solve_qp`.

    Returns:
        z: ``(B, n)`` (``(n,)`` unbatched), in the inputs' dtype; NaN where not ``ok``.
        ok: ``(B,)`` bool (``()`` unbatched): the problem was solved to tolerance (finite
            inputs, Q positive definite, a candidate active set passed the KKT check, and the
            solution passed the absolute check of :func:`attclf.qp._checks.kkt_residual`).
    """
    Q, p, G, h, batched = broadcast(Q, p, G, h)
    check_candidate_count(G.shape[1], G.shape[2])
    z, _, _, status, _ = solve(Q, p, G, h, tolerances)
    ok = status == SOLVED
    z = torch.where(ok[:, None], z, math.nan)
    return (z, ok) if batched else (z[0], ok[0])


def solve(Q: Tensor, p: Tensor, G: Tensor, h: Tensor,
          tol: QPTolerances) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Batch-first ``(Q, p, G, h)`` -> ``z (B, n)``, ``lam (B, m)``, ``active (B, m)`` bool,
    ``status (B,)`` int8 (``SOLVED``, ``NOT_FINITE``, ``NOT_PD``, ``NO_CANDIDATE``,
    ``NOT_ACCURATE``: the absolute KKT check failed) and ``residual (B,)`` float64 (the relative
    KKT residual). Entries of unsolved problems are meaningless. Differentiable through z and lam."""
    B, m, n = G.shape
    if B == 0:  # no problems: empty outputs (still in the graph, so a backward pass runs)
        zero = (Q.sum() + p.sum() + G.sum() + h.sum()) * 0
        f64 = torch.float64
        return (zero.expand(0, n), zero.expand(0, m), torch.zeros(0, m, dtype=torch.bool, device=G.device),
                torch.zeros(0, dtype=torch.int8, device=G.device), torch.zeros(0, dtype=f64, device=G.device))
    # The TorchScript tracer records an autograd.Function as one opaque node, which the ONNX
    # exporter does not map back reliably: a traced graph gets the forward's ops themselves.
    traced = torch.jit.is_tracing()
    run = _TensorQP.forward if traced else _TensorQP.apply
    if B > CHUNK and not (traced or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export()):
        # chunks bound the memory: the candidate tableaus take ~7 KB per problem at n = 3,
        # m = 5, so a whole batch of 1e6 would need ~7 GB at once (a traced graph stays one
        # piece: its batch size is symbolic)
        parts = [run(Q[i:i + CHUNK], p[i:i + CHUNK], G[i:i + CHUNK], h[i:i + CHUNK], tol)[:5] for i in range(0, B, CHUNK)]
        return tuple(torch.cat(part) for part in zip(*parts))  # type: ignore[return-value]
    return run(Q, p, G, h, tol)[:5]


# --------------------------------------------------------------------------- candidate tree


@dataclass(frozen=True)
class _Level:
    """How one tree level (subsets of size k >= 1) is computed from level k - 1.

    The parent level's tableaus, ``(N_parent, m, w, B)`` viewed as ``(N_parent * m * w, B)``,
    are read with one ``index_select`` of ``gather``, laid out as ``[rest | col | row | piv]``:
    the kept columns ``1:`` of every parent row (only the last column, c, for the leaves),
    the pivot column, the pivot row's kept part and the pivot.
    """

    gather: Tensor  # (L,) long
    rest_shape: tuple[int, ...]  # (N, m, w - 1) or, for the leaves, (N, m)
    row_shape: tuple[int, ...]  # (N, w - 1) or (N,)
    unit: Tensor  # (N, m, 1) float64: one-hot of the pivot row
    sizes: tuple[int, int, int, int]  # lengths of the four parts of ``gather``


@dataclass(frozen=True)
class _Tree:
    levels: tuple[_Level, ...]
    active: Tensor  # (N_total, m) bool: rows of each node's subset, nodes ordered by size
    subset: Tensor  # (N_total, kmax) long: the subset's rows, padded with m
    block: Tensor  # (N_total, kmax * kmax) long: flat index of M_SS in M (m*m: 1, m*m+1: 0)


@functools.lru_cache(maxsize=64)
def _tree(m: int, kmax: int, device: torch.device) -> _Tree:
    """All subsets of at most ``kmax`` of ``m`` rows, as a tree S -> S + {j}, j > max S.

    Cached, so built outside any tracer's dispatch modes and outside inference mode: an
    exporter must see (and the cache keep) real, normal constant tensors, whichever call
    builds them.
    """
    with _disable_current_modes(), torch.inference_mode(False):
        return _build_tree(m, kmax, device)


def _build_tree(m: int, kmax: int, device: torch.device) -> _Tree:
    """:func:`_tree`, built.

    Level k's tableaus keep the columns of rows k..m-1 and c: a child only pivots on rows
    after its parent's last one, so columns of earlier rows are never read again.
    """
    sets: list[tuple[int, ...]] = [()]
    parents: list[tuple[int, ...]] = [()]
    levels = []
    for k in range(1, kmax + 1):
        w = m - k + 2  # parent tableau width: rows k-1..m-1, then c
        leaf = k == kmax
        rest, col, row, piv, unit, children = [], [], [], [], [], []
        for a, s in enumerate(parents):
            for j in range(s[-1] + 1 if s else 0, m):
                base = a * m * w
                jc = j - (k - 1)
                rest += [base + i * w + w - 1 for i in range(m)] if leaf else [
                    base + i * w + c for i in range(m) for c in range(1, w)
                ]
                col += [base + i * w + jc for i in range(m)]
                row += [base + j * w + w - 1] if leaf else [base + j * w + c for c in range(1, w)]
                piv.append(base + j * w + jc)
                unit.append([float(i == j) for i in range(m)])
                children.append(s + (j,))
        N = len(children)
        unit_t = torch.tensor(unit, dtype=torch.float64, device=device)
        levels.append(
            _Level(
                gather=torch.tensor(rest + col + row + piv, device=device),
                rest_shape=(N, m) if leaf else (N, m, w - 1),
                row_shape=(N,) if leaf else (N, w - 1),
                unit=unit_t[:, :, None],
                sizes=(len(rest), len(col), len(row), len(piv)),
            )
        )
        sets += children
        parents = children
    # The kernel's node tables list the same subsets in the same order (tested): one source
    # for the active masks and subsets of both paths.
    *_, subset, active = _kernel.node_tables(m, kmax)
    assert subset.shape[0] == len(sets)
    # built in NumPy: the first call may happen under a tracer, which must see only constants
    block = np.full((len(sets), kmax, kmax), m * m + 1, dtype=np.int64)
    for i, s in enumerate(sets):
        block[i][np.diag_indices(kmax)] = m * m
        for a, ra in enumerate(s):
            for b, rb in enumerate(s):
                block[i, a, b] = ra * m + rb
    return _Tree(tuple(levels), torch.from_numpy(active).to(device), torch.from_numpy(subset).to(device),
                 torch.from_numpy(block.reshape(len(sets), -1)).to(device))


# --------------------------------------------------------------------------- numerics
# Internal tensors are float64 in "batch last" layout: a batch of (r, c) matrices is (r, c, B),
# so every elementwise op runs over contiguous batch rows.


def _gauss_jordan(aug: Tensor, min_pivot: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """Gauss-Jordan elimination without pivoting: ``[A | R] -> [I | A^{-1} R]``.

    Out of place, row by row, so that every exporter can follow it.

    Args:
        aug: ``(k, w, B)`` with ``A = aug[:, :k]`` symmetric positive definite.
        min_pivot: ``(k, B)``; if given, the second result is ``(B,)`` bool, whether every
            pivot exceeded it (for symmetric A the pivots are the Schur complements, so this
            is the positive-definiteness test that Cholesky would do).
    """
    rows = list(aug.unbind(0))
    ok = None
    for j in range(len(rows)):
        piv = rows[j][j]
        if min_pivot is not None:
            ok_j = piv > min_pivot[j]
            ok = ok_j if ok is None else ok & ok_j
        r = rows[j] / piv
        rows = [r if i == j else row - row[j : j + 1] * r for i, row in enumerate(rows)]
    return torch.stack(rows), ok


def _sym(Q: Tensor) -> Tensor:
    """``(Q + Q') / 2`` of a batch-first ``(B, n, n)``."""
    return (Q + Q.transpose(1, 2)) * 0.5


def _diag(x: Tensor) -> Tensor:
    """The diagonal ``(k, B)`` of a batch-last ``(k, w, B)``, ``k <= w`` (a strided slice: the
    TorchScript-based ONNX exporter's ``diagonal`` does not type-check in onnxruntime)."""
    k, w, B = x.shape
    return x.reshape(k * w, B)[:: w + 1][:k]


def _relayout(x: Tensor, dtype: torch.dtype) -> Tensor:
    """``x`` as a new contiguous tensor of ``dtype``, in one copy."""
    return x.to(dtype, copy=True, memory_format=torch.contiguous_format)


class _TensorQP(torch.autograd.Function):
    """Batch-first ``(Q, p, G, h, tol) -> (z, lam, active, status, residual, *saved)``; ``saved``
    are the factors the backward pass reads (outputs, so that ``setup_context`` can keep them).
    The forward is plain tensor ops, so ``torch.func.vmap`` can batch it."""

    generate_vmap_rule = True

    @staticmethod
    def forward(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, tol: QPTolerances):
        B, m, n = G.shape
        tree = _tree(m, min(m, n), G.device)
        Qinv, V, W, finite, q_ok = _factor(Q, p, G, tol.q_pivot)
        ht = h.T.to(torch.float64)  # (m, B); strided, read once
        finite = finite & ht.sum(0).isfinite()

        # Dual LCP data M = G Q^{-1} G', c = h + G Q^{-1} p, rows scaled to unit
        # Q^{-1}-norm (zero rows keep scale 1).
        d = _diag(W[:m])
        s = torch.where(d > 0, d, 1.0).rsqrt()
        Mn = W[:m, :m] * (s[:, None] * s[None])
        cn = (ht + W[:m, m]) * s

        best, viol_best, C, scale = _enumerate(Mn, cn, tree, tol)
        status = torch.where(~finite, NOT_FINITE, torch.where(~q_ok, NOT_PD, torch.where(
            viol_best <= tol.accept * scale, SOLVED, NO_CANDIDATE))).to(torch.int8)

        active = tree.active.index_select(0, best)  # (B, m)
        lam_t = C.gather(0, best.expand(m, B)[None])[0] * active.T * s
        z_t = -(V[:, m] + (V[:, :m] * lam_t[None]).sum(1))
        f64 = torch.float64
        residual = kkt_residual(_sym(Q.to(f64)), p.to(f64), G.to(f64), h.to(f64), z_t.T, lam_t.T)
        status = torch.where((status == SOLVED) & ~(residual <= tol.residual), NOT_ACCURATE, status).to(torch.int8)
        return (_relayout(z_t.T, Q.dtype), _relayout(lam_t.T, Q.dtype), active, status, residual,
                Qinv, V[:, :m], Mn, s, z_t, lam_t, best)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        G = inputs[2]
        m, n = G.shape[-2:]
        ctx.save_for_backward(*output[5:])
        ctx.tree = _tree(m, min(m, n), G.device)
        ctx.mark_non_differentiable(*output[2:])

    @staticmethod
    @once_differentiable
    def backward(ctx, gz: Tensor, glam: Tensor, *_unused: Tensor):
        # Implicit differentiation of the KKT system of the active set S (rows of S as
        # equalities): K [vz; vlam] = [gz; glam_S] with K = [[Q, G_S'], [G_S, 0]], then
        # dp = -vz, dQ = -sym(vz z'), dh_S = vlam, dG_S = -(lam vz' + vlam z'). K is solved
        # through its Schur complement M_SS vlam = G_S Q^{-1} gz - glam_S.
        Qinv, Y, Mn, s, z, lam, best = ctx.saved_tensors
        return (*backward(Qinv, Y, Mn, s, z, lam, best, ctx.tree, gz, glam), None)


def backward(Qinv: Tensor, Y: Tensor, Mn: Tensor, s: Tensor, z: Tensor, lam: Tensor, best: Tensor, tree: _Tree,
             gz: Tensor, glam: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(dQ, dp, dG, dh)`` from the saved factors (batch last) and ``dz (B, n)``, ``dlam (B, m)``."""
    _n, m, B = Y.shape
    f64 = torch.float64
    gz_t = _relayout(gz.T, f64)
    r = ((Y * gz_t[:, None]).sum(0) - glam.T) * s  # normalised rows, (m, B)

    # M_SS in normalised rows, padded to kmax with identity rows (pad index m).
    k = tree.subset.shape[1]
    zero = torch.zeros(1, B, dtype=f64, device=Y.device)
    Mext = torch.cat([Mn.reshape(m * m, B), zero + 1, zero])
    Mss = Mext.gather(0, tree.block.index_select(0, best).T).view(k, k, B)
    subset = tree.subset.index_select(0, best).T  # (k, B)
    rhs = torch.cat([r, zero]).gather(0, subset)
    aug, _ = _gauss_jordan(torch.cat([Mss, rhs[:, None]], 1))
    # out of place: under torch.func (vmap of grad, jacrev) the cotangents are batched, the zeros not
    v = torch.zeros(m + 1, B, dtype=f64, device=Y.device).scatter_add(0, subset, aug[:, k])
    v = v[:m] * s

    vz = (Qinv * gz_t[None]).sum(1) - (Y * v[None]).sum(1)
    vzz = vz[:, None] * z[None]
    gQ = -0.5 * (vzz + vzz.transpose(0, 1))
    gG = -(lam[:, None] * vz[None] + v[:, None] * z[None])
    dtype = gz.dtype
    return (_relayout(gQ.permute(2, 0, 1), dtype), _relayout(-vz.T, dtype),
            _relayout(gG.permute(2, 0, 1), dtype), _relayout(v.T, dtype))


def _factor(Q: Tensor, p: Tensor, G: Tensor, q_pivot: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """``Q^{-1}``, ``V = Q^{-1} [G' | p]`` and ``W = [G; p'] Q^{-1} [G' | p]``, batch last.

    Returns ``Qinv (n, n, B)``, ``V (n, m + 1, B)``, ``W (m + 1, m + 1, B)``, and ``(B,)``
    flags: inputs finite, Q positive definite (every elimination pivot above
    ``q_pivot |Q_jj|``). Batched LAPACK calls cost ~1 us per matrix on CPU, so the
    elimination is elementwise over the whole batch instead.
    """
    B, _m, n = G.shape
    f64 = torch.float64
    Q = Q.to(f64)
    # [sym(Q) | I | G' | p], batch last
    aug = torch.cat([_sym(Q).permute(1, 2, 0), torch.eye(n, dtype=f64, device=Q.device)[:, :, None].expand(n, n, B),
                     G.to(f64).permute(2, 1, 0), p.to(f64).T[:, None]], 1)
    finite = aug.sum((0, 1)).isfinite()
    U = aug[:, 2 * n :]  # [G' | p]
    aug, q_ok = _gauss_jordan(aug, q_pivot * _diag(aug[:, :n]).abs())
    assert q_ok is not None  # (given min_pivot, the elimination reports the pivots)
    V = aug[:, 2 * n :]
    W = U[0, :, None] * V[0, None]
    for l in range(1, n):
        W = torch.addcmul(W, U[l, :, None], V[l, None])
    return aug[:, n : 2 * n], V, W, finite, q_ok


def _select(C: Tensor, viol: Tensor, cn: Tensor, tie: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pick the node with the smallest violation ``viol (N, B)``."""
    scale = cn.abs().amax(0) + 1
    # torch.min(dim) is ~2x faster than argmin on CPU and also returns the first minimum
    # (= the smallest S)
    best = torch.clamp(viol, min=tie * scale).min(0).indices
    return best, viol.gather(0, best[None])[0], C, scale


def _enumerate(Mn: Tensor, cn: Tensor, tree: _Tree, tol: QPTolerances) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Principal pivoting of the LCP tableau ``[Mn | cn]`` over the candidate tree.

    Pivoting on row j swaps the roles of ``w_j`` and ``lam_j``: row j becomes
    ``-row_j / piv``, every other row i becomes ``row_i - T_ij row_j / piv`` (hence the one-hot
    added to the pivot column). A pivot at or below ``tol.pivot`` (dependent rows) is
    replaced by NaN, which poisons the node and its whole subtree.

    Args:
        Mn: ``(m, m, B)`` row-normalised ``G Q^{-1} G'``; cn: ``(m, B)``.

    Returns:
        best: ``(B,)`` chosen node; viol: ``(B,)`` its violation ``max(-lam_S, -w)``;
        C: ``(N_total, m, B)`` every node's basic solution (``lam`` on S, ``w`` off S);
        scale: ``(B,)`` the scale of the tolerances.
    """
    m, B = cn.shape
    T = torch.cat([Mn, cn[:, None]], 1)  # tableau of S = {}: (1, m, m + 1, B) flattened
    cols = [cn[None]]
    for depth, lev in enumerate(tree.levels):
        if depth == 0 and len(lev.rest_shape) == 3:
            # Level 1 has one parent, the root: its parts are views of T, no gather (the
            # gather would copy the root's m x m block once per child).
            rest, colj, rowj, piv = T[:, 1:].expand(m, m, m, B), T[:, :m].transpose(0, 1), T[:, 1:], _diag(T)
        else:
            rest, colj, rowj, piv = T.reshape(-1, B).index_select(0, lev.gather).split(lev.sizes)
            rest, colj, rowj = rest.view(*lev.rest_shape, B), colj.view(*lev.unit.shape[:2], B), rowj.view(*lev.row_shape, B)
        piv = torch.where(piv > tol.pivot, piv, math.nan)
        u = colj + lev.unit
        if rest.ndim == 3:  # leaves: only the basic solution
            T = torch.addcmul(rest, u, (rowj / piv)[:, None], value=-1)
            cols.append(T)
        else:
            ratio = (rowj / piv[:, None])[:, None]
            T = torch.addcmul(rest, u[:, :, None], ratio, value=-1)
            cols.append(T[:, :, -1])
    C = torch.cat(cols)
    return _select(C, C.amin(1).neg().nan_to_num(nan=math.inf), cn, tol.tie)
