"""Exact, batched, differentiable solver for small dense QPs.

Solves, for every batch element independently,

    min_z  0.5 z' Q z + p' z    s.t.  G z <= h,          Q (n, n) positive definite,

which is the form of the paper's CLF-QP (eq. 3, with the slack variable of the relaxed CLF
constraint as one more entry of ``z``). Sizes are small (the project uses n = 3, m = 5; the
solver is meant for n <= 4, m <= 10), so instead of iterating we enumerate every candidate
active set at once and pick the one that satisfies the KKT conditions:

1. ``Q^{-1}`` by Gauss-Jordan elimination (no pivoting: Q is positive definite; a pivot that
   is not clearly positive means it is not).
2. Dual LCP: with ``M = G Q^{-1} G'`` and ``c = h + G Q^{-1} p`` the optimum is
   ``z = -Q^{-1}(p + G' lam)`` where ``w = M lam + c >= 0, lam >= 0, lam' w = 0``. Rows are
   scaled to unit ``Q^{-1}``-norm, so ``diag(M) = 1`` and all tolerances are relative.
3. Every subset S of at most ``min(m, n)`` rows is a principal pivot of the LCP tableau
   ``[M | c]``. Subsets form a tree (S + {j}, j > max S), so each tree level is one batched
   rank-one update of its parents' tableaus; the last column of a node's tableau holds
   ``lam_S`` on S and ``w`` off S, so the node is a solution iff that column is >= 0. A pivot
   (Schur complement) near zero means the rows of S are linearly dependent: the node and its
   subtree are discarded, which is what handles duplicate and parallel rows.
4. The node with the smallest violation wins (ties within round-off go to the smallest S, so
   a row that is active with zero multiplier stays out of S). ``lam`` and ``z`` follow in
   closed form from that node.

Gradients come from implicit differentiation of the KKT system of the chosen active set S
(rows of S as equalities), solved exactly with the same Schur complement; they are correct
wherever S is locally constant, and a valid one-sided derivative where it is degenerate.

Everything runs in float64 (float32 inputs are converted once and results converted back).
On the CPU every problem is solved by one compiled loop (:mod:`attclf.qp_kernel`, the same
algorithm problem by problem, so it can stop at the first subset that solves the problem);
elsewhere, and to diagnose any failure, as tensor ops over the batch in a "batch last"
layout that keeps the inner loops contiguous, on the inputs' device. Without gradients the
CPU path skips the autograd node altogether. The only host synchronisation of the tensor
path is one check that every problem was solved; failures are then diagnosed on the host
(cold path).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linprog
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from attclf import qp_kernel

__all__ = [
    "InfeasibleQPError",
    "QPError",
    "QPInputError",
    "QPLayer",
    "QPSolution",
    "QPSolverError",
    "solve_qp",
    "solve_qp_arrays",
    "solve_qp_full",
]

# Schur complement of the row-normalised M below this: the rows of S are linearly dependent
# (angle between a row and the span of the others below ~1e-6 rad in the Q^{-1} metric).
_PIVOT_TOL = 1e-12
# Q is not positive definite if an elimination pivot is below this times |Q_jj|.
_Q_PIVOT_TOL = 1e-12
# Candidate violations below this (relative) count as exact, so the smallest S wins a tie.
_TIE_TOL = 1e-10
# The best candidate's violation must be below this (relative), else the problem failed.
_ACCEPT_TOL = 1e-8
# Beyond this many candidate active sets the enumeration is the wrong method.
_MAX_CANDIDATES = 20_000
# Infeasibility is confirmed when no point violates every (normalised) row by less than this.
_INFEASIBLE_MARGIN = 1e-9
_MAX_LISTED = 10
# CPU problems go through the compiled kernel (attclf.qp_kernel); False sends them through the
# tensor path as on a GPU (tests compare the two).
CPU_KERNEL = qp_kernel.AVAILABLE


class QPError(ValueError):
    """Base class of the solver's errors; ``indices`` are the offending batch indices."""

    def __init__(self, message: str, indices: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.indices = tuple(indices)


class QPInputError(QPError):
    """Mis-shaped, non-finite or otherwise invalid inputs (e.g. Q not positive definite)."""


class InfeasibleQPError(QPError):
    """No z satisfies ``G z <= h`` (confirmed by a linear program)."""


class QPSolverError(QPError):
    """The problem is feasible but no candidate active set passed the KKT check."""


class QPSolution(NamedTuple):
    """Solution of a batch of QPs.

    Attributes:
        z: minimiser, ``(B, n)`` (``(n,)`` for unbatched inputs).
        lam: multipliers of ``G z <= h``, ``(B, m)``; zero off the active set.
        active: ``(B, m)`` bool, the active set S used for the solution and its gradient:
            linearly independent rows with ``G_S z = h_S``. A row that is active with zero
            multiplier is normally not in S.
    """

    z: Tensor
    lam: Tensor
    active: Tensor


def solve_qp(Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> Tensor:
    """Solve ``min 0.5 z'Qz + p'z  s.t.  G z <= h`` for a batch of small QPs.

    Args:
        Q: ``(B, n, n)`` or ``(n, n)``, positive definite (only its symmetric part is used).
        p: ``(B, n)`` or ``(n,)``.
        G: ``(B, m, n)`` or ``(m, n)``.
        h: ``(B, m)`` or ``(m,)``.
        Unbatched arguments broadcast against batched ones; all share dtype (float32 or
        float64) and device.

    Returns:
        z, ``(B, n)``, or ``(n,)`` if every argument is unbatched; differentiable w.r.t. all
        four inputs.

    Raises:
        QPInputError: bad shapes, dtypes, non-finite values, Q not positive definite.
        InfeasibleQPError: some problems have no feasible point (``.indices`` names them).
        QPSolverError: numerical failure on a feasible problem.
    """
    return solve_qp_full(Q, p, G, h).z


def solve_qp_full(Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> QPSolution:
    """Like :func:`solve_qp` but also returns the multipliers and the active set."""
    Q, p, G, h, batched = _broadcast(Q, p, G, h)
    B, m, n = G.shape
    needs_grad = torch.is_grad_enabled() and any(x.requires_grad for x in (Q, p, G, h))
    out = None
    if not needs_grad and _on_kernel(G):  # a control step: no autograd node
        found = _solve_kernel(Q, p, G, h)
        out = None if found is None else _kernel_outputs(found, Q.dtype)
    z, lam, active = _QPFunction.apply(Q, p, G, h) if out is None else out
    if not batched:
        return QPSolution(z[0], lam[0], active[0])
    return QPSolution(z, lam, active)


def tolerances() -> tuple[float, float, float, float]:
    """The pivot, Q-pivot, tie and acceptance tolerances, for :func:`attclf.qp_kernel.forward`
    (read at call time, so a test that changes a constant changes every path)."""
    return _PIVOT_TOL, _Q_PIVOT_TOL, _TIE_TOL, _ACCEPT_TOL


def solve_qp_arrays(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray:
    """:func:`solve_qp` for NumPy arrays, without gradients: the control-step entry point.

    Takes batched float arrays ``Q (B, n, n)``, ``p (B, n)``, ``G (B, m, n)``, ``h (B, m)``
    and returns ``z (B, n)`` float64. The kernel solves them; a failure (or bad shapes) goes
    through :func:`solve_qp`, so the answers, the checks and the errors are its own.
    """
    Q, p, G, h = (np.ascontiguousarray(x, dtype=np.float64) for x in (Q, p, G, h))
    B, m, n = G.shape if G.ndim == 3 else (0, 0, 0)
    if CPU_KERNEL and B and m and n and (Q.shape, p.shape, h.shape) == ((B, n, n), (B, n), (B, m)):
        _check_candidate_count(m, n)
        *_, z, _, _, status = qp_kernel.forward(Q, p, G, h, tolerances())
        if not status.any():
            return z
    with torch.no_grad():
        return solve_qp(*(torch.from_numpy(np.array(x)) for x in (Q, p, G, h))).numpy()  # copies: inputs may be read-only views


class QPLayer(nn.Module):
    """A QP layer for fixed sizes ``n`` (variables) and ``m`` (rows), cvxpylayers style.

    Built once (which also builds the candidate tables); ``forward(Q, p, G, h)`` takes only
    tensors, with or without a batch dimension, and returns z (or a :class:`QPSolution` when
    ``return_multipliers``).
    """

    def __init__(self, n: int, m: int, return_multipliers: bool = False) -> None:
        super().__init__()
        if n < 1 or m < 1:
            raise QPInputError(f"QPLayer needs n >= 1 and m >= 1, got n={n}, m={m}")
        _check_candidate_count(m, n)
        self.n, self.m, self.return_multipliers = n, m, return_multipliers

    def forward(self, Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> Tensor | QPSolution:
        if G.shape[-2:] != (self.m, self.n):
            raise QPInputError(
                f"G: this layer was built for m={self.m}, n={self.n}, so G must have shape "
                f"(m, n) = ({self.m}, {self.n}) or (B, {self.m}, {self.n}); got {tuple(G.shape)}"
            )
        sol = solve_qp_full(Q, p, G, h)
        return sol if self.return_multipliers else sol.z

    def extra_repr(self) -> str:
        return f"n={self.n}, m={self.m}"


# --------------------------------------------------------------------------- input checks


def _broadcast(Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, bool]:
    """Validate shapes/dtypes and broadcast to ``(B, n, n), (B, n), (B, m, n), (B, m)``."""
    args = {"Q": Q, "p": p, "G": G, "h": h}
    for name, x in args.items():
        if not isinstance(x, Tensor):
            raise QPInputError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dtype not in (torch.float32, torch.float64):
            raise QPInputError(f"{name} must be float32 or float64, got {x.dtype}")
    if len({x.dtype for x in args.values()}) > 1 or len({x.device for x in args.values()}) > 1:
        desc = ", ".join(f"{k}: {x.dtype} on {x.device}" for k, x in args.items())
        raise QPInputError(f"Q, p, G, h must share dtype and device, got {desc}")
    if Q.ndim not in (2, 3) or Q.shape[-1] != Q.shape[-2] or Q.shape[-1] == 0:
        raise QPInputError(f"Q: expected shape (n, n) or (B, n, n) with n >= 1, got {tuple(Q.shape)}")
    n = Q.shape[-1]
    src = f"n={n} from Q {tuple(Q.shape)}"
    if p.ndim not in (1, 2) or p.shape[-1] != n:
        raise QPInputError(f"p: expected shape ({n},) or (B, {n}) ({src}), got {tuple(p.shape)}")
    if G.ndim not in (2, 3) or G.shape[-1] != n or G.shape[-2] == 0:
        raise QPInputError(
            f"G: expected shape (m, {n}) or (B, m, {n}) with m >= 1 ({src}), got {tuple(G.shape)}"
        )
    m = G.shape[-2]
    if h.ndim not in (1, 2) or h.shape[-1] != m:
        raise QPInputError(
            f"h: expected shape ({m},) or (B, {m}) (m={m} from G {tuple(G.shape)}), got {tuple(h.shape)}"
        )
    _check_candidate_count(m, n)
    sizes = {x.shape[0] for k, x in args.items() if x.ndim == (3 if k in "QG" else 2)}
    if len(sizes - {1}) > 1:
        desc = ", ".join(f"{k} {tuple(x.shape)}" for k, x in args.items())
        raise QPInputError(f"batch sizes do not broadcast: {desc}")
    batched = bool(sizes)
    B = max(sizes, default=1)
    # expand only where needed: every expand is one more autograd node in the backward pass
    shapes = {"Q": (B, n, n), "p": (B, n), "G": (B, m, n), "h": (B, m)}
    Q, p, G, h = (x if x.shape == shapes[k] else x.expand(shapes[k]) for k, x in args.items())
    return Q, p, G, h, batched


def _check_candidate_count(m: int, n: int) -> None:
    count = sum(math.comb(m, k) for k in range(min(m, n) + 1))
    if count > _MAX_CANDIDATES:
        raise QPInputError(
            f"m={m} rows and n={n} variables give {count} candidate active sets "
            f"(limit {_MAX_CANDIDATES}); this solver is for small QPs, use an iterative one"
        )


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
    *_, subset, active = qp_kernel.node_tables(m, kmax)
    assert subset.shape[0] == len(sets)
    block = torch.full((len(sets), kmax, kmax), m * m + 1, dtype=torch.long)
    for i, s in enumerate(sets):
        block[i].diagonal()[:] = m * m
        for a, ra in enumerate(s):
            for b, rb in enumerate(s):
                block[i, a, b] = ra * m + rb
    return _Tree(tuple(levels), torch.from_numpy(active).to(device), torch.from_numpy(subset).to(device),
                 block.flatten(1).to(device))


# --------------------------------------------------------------------------- numerics
# Internal tensors are float64 in "batch last" layout: a batch of (r, c) matrices is (r, c, B),
# so every elementwise op runs over contiguous batch rows.


def _gauss_jordan_(aug: Tensor, min_pivot: Tensor | None = None) -> Tensor | None:
    """Gauss-Jordan elimination without pivoting, in place: ``aug = [A | R] -> [I | A^{-1} R]``.

    Args:
        aug: ``(k, w, B)`` with ``A = aug[:, :k]`` symmetric positive definite.
        min_pivot: ``(k, B)``; if given, returns ``(B,)`` bool, whether every pivot exceeded
            it (for symmetric A the pivots are the Schur complements, so this is the
            positive-definiteness test that Cholesky would do).
    """
    ok = None
    for j in range(aug.shape[0]):
        row = aug[j]
        piv = row[j]
        if min_pivot is not None:
            ok_j = piv > min_pivot[j]
            ok = ok_j if ok is None else ok.logical_and_(ok_j)
        r = row / piv
        aug.sub_(aug[:, j : j + 1] * r)
        row.copy_(r)
    return ok


def _relayout(x: Tensor, dtype: torch.dtype) -> Tensor:
    """``x`` as a contiguous tensor of ``dtype`` in one copy (``Tensor.to`` keeps strides)."""
    return torch.empty(x.shape, dtype=dtype, device=x.device).copy_(x)


def _forward_torch(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, tree: "_Tree") -> tuple[Tensor, ...]:
    """The solve, batch last: ``Qinv (n, n, B)``, ``V (n, m + 1, B)``, ``Mn (m, m, B)``,
    ``s (m, B)``, ``z (n, B)``, ``lam (m, B)``, ``best (B,)``. Raises on unsolved problems."""
    B, m, n = G.shape
    Qinv, V, W, finite, q_ok = _factor(Q, p, G)
    ht = h.T.to(torch.float64)  # (m, B); strided, read once
    finite = finite & ht.sum(0).isfinite()

    # Dual LCP data M = G Q^{-1} G', c = h + G Q^{-1} p, rows scaled to unit
    # Q^{-1}-norm (zero rows keep scale 1).
    d = W[:m].diagonal(0, 0, 1).T
    s = torch.where(d > 0, d, 1.0).rsqrt()
    Mn = W[:m, :m] * (s[:, None] * s[None])
    cn = (ht + W[:m, m]) * s

    best, viol_best, C, scale = _enumerate(Mn, cn, tree)
    solved = finite & q_ok & (viol_best <= _ACCEPT_TOL * scale)
    if not bool(solved.all()):
        _diagnose(Q, p, G, h, finite, q_ok, solved)

    active = tree.active.index_select(0, best)  # (B, m)
    lam_t = C.gather(0, best.expand(m, B)[None])[0] * active.T * s
    z_t = -(V[:, m] + (V[:, :m] * lam_t[None]).sum(1))
    return Qinv, V, Mn, s, z_t, lam_t, best


_NP_DTYPE = {torch.float32: np.float32, torch.float64: np.float64}


def _on_kernel(G: Tensor) -> bool:
    return CPU_KERNEL and G.device.type == "cpu"


def _array(x: Tensor) -> np.ndarray:
    """``x`` as a C-contiguous float64 array (the kernel's one compiled signature)."""
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


def _solve_kernel(Q: Tensor, p: Tensor, G: Tensor, h: Tensor) -> tuple[np.ndarray, ...] | None:
    """:func:`attclf.qp_kernel.forward` on CPU tensors: ``(Qinv, Y, Mn, s, z, lam, best)``,
    batch first, or None if some problem was not solved (the tensor path then decides)."""
    *found, status = qp_kernel.forward(_array(Q), _array(p), _array(G), _array(h), tolerances())
    return None if status.any() else tuple(found)


def _kernel_outputs(found: tuple[np.ndarray, ...], dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """``z (B, n)``, ``lam (B, m)`` (copies: the backward pass keeps the kernel's arrays) and
    ``active (B, m)``."""
    z, lam, best = found[4], found[5], found[6]
    m, n = lam.shape[1], z.shape[1]
    active = qp_kernel.node_tables(m, min(m, n))[4][best]
    return torch.from_numpy(z.astype(_NP_DTYPE[dtype])), torch.from_numpy(lam.astype(_NP_DTYPE[dtype])), torch.from_numpy(active)


class _QPFunction(torch.autograd.Function):
    """Batch-first ``(Q, p, G, h) -> (z, lam, active)``; see the module docstring."""

    @staticmethod
    def forward(ctx, Q: Tensor, p: Tensor, G: Tensor, h: Tensor):  # type: ignore[override]
        B, m, n = G.shape
        ctx.kernel = None
        if _on_kernel(G):
            found = _solve_kernel(Q, p, G, h)
            if found is not None:
                ctx.kernel = found  # arrays of our own: nothing else holds or changes them
                z, lam, active = _kernel_outputs(found, Q.dtype)
                ctx.mark_non_differentiable(active)
                return z, lam, active
        tree = _tree(m, min(m, n), G.device)
        Qinv, V, Mn, s, z_t, lam_t, best = _forward_torch(Q, p, G, h, tree)
        active = tree.active.index_select(0, best)  # (B, m)

        ctx.save_for_backward(Qinv, V[:, :m], Mn, s, z_t, lam_t, best)
        ctx.tree = tree
        ctx.mark_non_differentiable(active)
        return _relayout(z_t.T, Q.dtype), _relayout(lam_t.T, Q.dtype), active

    @staticmethod
    @once_differentiable
    def backward(ctx, gz: Tensor, glam: Tensor, _gactive: Tensor):  # type: ignore[override]
        # Implicit differentiation of the KKT system of the active set S (rows of S as
        # equalities): K [vz; vlam] = [gz; glam_S] with K = [[Q, G_S'], [G_S, 0]], then
        # dp = -vz, dQ = -sym(vz z'), dh_S = vlam, dG_S = -(lam vz' + vlam z'). K is solved
        # through its Schur complement M_SS vlam = G_S Q^{-1} gz - glam_S.
        if ctx.kernel is not None:
            grads = qp_kernel.backward(*ctx.kernel, _array(gz), _array(glam))
            return tuple(torch.from_numpy(g).to(gz.dtype) for g in grads)
        Qinv, Y, Mn, s, z, lam, best = ctx.saved_tensors
        tree: _Tree = ctx.tree
        n, m, B = Y.shape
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
        aug = torch.cat([Mss, rhs[:, None]], 1)
        _gauss_jordan_(aug)
        v = torch.zeros(m + 1, B, dtype=f64, device=Y.device).scatter_add_(0, subset, aug[:, k])
        v = v[:m] * s

        vz = (Qinv * gz_t[None]).sum(1) - (Y * v[None]).sum(1)
        vzz = vz[:, None] * z[None]
        gQ = -0.5 * (vzz + vzz.transpose(0, 1))
        gG = -(lam[:, None] * vz[None] + v[:, None] * z[None])
        dtype = gz.dtype
        return (_relayout(gQ.permute(2, 0, 1), dtype), _relayout(-vz.T, dtype),
                _relayout(gG.permute(2, 0, 1), dtype), _relayout(v.T, dtype))


def _factor(Q: Tensor, p: Tensor, G: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """``Q^{-1}``, ``V = Q^{-1} [G' | p]`` and ``W = [G; p'] Q^{-1} [G' | p]``, batch last.

    Returns ``Qinv (n, n, B)``, ``V (n, m + 1, B)``, ``W (m + 1, m + 1, B)``, and ``(B,)``
    flags: inputs finite, Q positive definite (every elimination pivot above
    ``_Q_PIVOT_TOL |Q_jj|``). Batched LAPACK calls cost ~1 us per matrix on CPU, so the
    elimination is elementwise over the whole batch instead.
    """
    B, m, n = G.shape
    # [sym(Q) | I | G' | p] written straight into the batch-last layout (no cat, one pass)
    aug = torch.empty(n, 2 * n + m + 1, B, dtype=torch.float64, device=Q.device)
    torch.add(Q, Q.mT, alpha=1.0, out=aug[:, :n].permute(2, 0, 1))
    aug[:, :n].mul_(0.5)
    aug[:, n:2 * n] = torch.eye(n, dtype=torch.float64, device=Q.device)[:, :, None]
    aug[:, 2 * n:2 * n + m] = G.permute(2, 1, 0)
    aug[:, -1] = p.T
    finite = aug.sum((0, 1)).isfinite()
    U = aug[:, 2 * n :].clone()  # [G' | p]
    q_ok = _gauss_jordan_(aug, _Q_PIVOT_TOL * aug[:, :n].diagonal(0, 0, 1).T.abs())
    V = aug[:, 2 * n :]
    W = U[0, :, None] * V[0, None]
    for l in range(1, n):
        W.addcmul_(U[l, :, None], V[l, None])
    return aug[:, n : 2 * n], V, W, finite, q_ok


def _select(C: Tensor, viol: Tensor, cn: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pick the node with the smallest violation ``viol (N, B)``."""
    scale = cn.abs().amax(0).add_(1)
    # torch.min(dim) is ~2x faster than argmin on CPU and also returns the first minimum
    # (= the smallest S)
    best = torch.clamp(viol, min=_TIE_TOL * scale).min(0).indices
    return best, viol.gather(0, best[None])[0], C, scale


def _enumerate(Mn: Tensor, cn: Tensor, tree: _Tree) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Principal pivoting of the LCP tableau ``[Mn | cn]`` over the candidate tree.

    Pivoting on row j swaps the roles of ``w_j`` and ``lam_j``: row j becomes
    ``-row_j / piv``, every other row i becomes ``row_i - T_ij row_j / piv`` (hence the one-hot
    added to the pivot column). A pivot at or below ``_PIVOT_TOL`` (dependent rows) is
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
            rest, colj, rowj, piv = T[:, 1:].expand(m, m, m, B), T[:, :m].transpose(0, 1), T[:, 1:], T.diagonal(0, 0, 1).T
        else:
            rest, colj, rowj, piv = T.reshape(-1, B).index_select(0, lev.gather).split(lev.sizes)
            rest, colj, rowj = rest.view(*lev.rest_shape, B), colj.view(*lev.unit.shape[:2], B), rowj.view(*lev.row_shape, B)
        piv = torch.where(piv > _PIVOT_TOL, piv, math.nan)
        u = colj + lev.unit
        if rest.ndim == 3:  # leaves: only the basic solution
            T = rest.addcmul_(u, (rowj / piv)[:, None], value=-1)
            cols.append(T)
        else:
            ratio = (rowj / piv[:, None])[:, None]
            # in place on a gathered copy; level 1's rest is a view of the root
            T = torch.addcmul(rest, u[:, :, None], ratio, value=-1) if depth == 0 else rest.addcmul_(u[:, :, None], ratio, value=-1)
            cols.append(T[:, :, -1])
    C = torch.cat(cols)
    return _select(C, C.amin(1).neg_().nan_to_num_(nan=math.inf), cn)


# --------------------------------------------------------------------------- cold path


def _diagnose(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, finite: Tensor, q_ok: Tensor, solved: Tensor) -> None:
    """Raise the error that explains why ``solved`` is False somewhere (host-side)."""
    bad_finite = [
        f"{name} at batch indices {_fmt(_nonzero(~torch.isfinite(x).flatten(1).all(1)))}"
        for name, x in (("Q", Q), ("p", p), ("G", G), ("h", h))
        if not bool(torch.isfinite(x).all())
    ]
    if bad_finite:
        raise QPInputError("non-finite values in " + "; ".join(bad_finite), _nonzero(~finite))
    bad_q = _nonzero(~q_ok)
    if bad_q:
        raise QPInputError(
            f"Q is not positive definite (or numerically singular) at batch indices {_fmt(bad_q)}",
            bad_q,
        )
    infeasible, margins, failed = [], [], []
    for i in _nonzero(~solved):
        margin = _infeasibility_margin(G[i].detach().cpu().double().numpy(), h[i].detach().cpu().double().numpy())
        if margin is not None and margin > _INFEASIBLE_MARGIN:
            infeasible.append(i)
            margins.append(margin)
        else:
            failed.append(i)
    if infeasible:
        also = f"; numerical failure at batch indices {_fmt(failed)}" if failed else ""
        raise InfeasibleQPError(
            f"QP infeasible at batch indices {_fmt(infeasible)}: no z satisfies G z <= h "
            f"(smallest possible largest violation of a unit-norm row: {_fmt(margins)}){also}",
            tuple(infeasible),
        )
    raise QPSolverError(
        f"no candidate active set passed the KKT check at batch indices {_fmt(failed)} "
        "(feasible problems; nearly dependent rows or extreme scaling?)",
        tuple(failed),
    )


def _infeasibility_margin(G: np.ndarray, h: np.ndarray) -> float | None:
    """``min_z max_i (g_i z - h_i) / |g_i|`` clipped at -1, by linprog; None if it fails."""
    norms = np.linalg.norm(G, axis=1)
    norms[norms == 0] = 1.0
    m, n = G.shape
    A = np.hstack([G / norms[:, None], -np.ones((m, 1))])
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    res = linprog(cost, A_ub=A, b_ub=h / norms, bounds=[(None, None)] * n + [(-1.0, None)], method="highs")
    return float(res.x[-1]) if res.status == 0 else None


def _nonzero(mask: Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in torch.nonzero(mask.cpu()).flatten())


def _fmt(values: list | tuple) -> str:
    shown = ", ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in values[:_MAX_LISTED])
    more = f", ... ({len(values)} in all)" if len(values) > _MAX_LISTED else ""
    return f"[{shown}{more}]"
