"""Exact, batched, differentiable solver for small dense QPs.

Solves, for every batch element independently,

    min_z  0.5 z' Q z + p' z    s.t.  G z <= h,  A z = b,      Q (n, n) positive definite,

which is the form of the paper's CLF-QP (eq. 3, with the slack variable of the relaxed CLF
constraint as one more entry of ``z``). Sizes are small (the project uses n = 3, m = 5), so
instead of iterating we enumerate every candidate active set at once and pick the one that
satisfies the KKT conditions (equality rows enter as two opposite inequality rows):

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
Two paths, one algorithm: the kernel (:mod:`attclf.qp._kernel`, one numba-compiled loop over
the problems on the CPU, which stops at the first subset that solves a problem) and the
tensor path (:mod:`attclf.qp._tensor`, batched torch ops on any device, traceable). Past
``MAX_CANDIDATES`` candidate sets, and for results that fail the absolute KKT check
(:mod:`attclf.qp._checks`), a batched interior-point method with an exact polish
(:mod:`attclf.qp._ipm`) solves. Failures are diagnosed on the host (:mod:`attclf.qp._diagnose`).
"""

from attclf.qp._errors import (
    InfeasibleQPError,
    QPError,
    QPInputError,
    QPSolverError,
    UnboundedQPError,
)
from attclf.qp._solve import QPSolution, solve_qp, solve_qp_arrays, solve_qp_full
from attclf.qp._tensor import tensor_solve
from attclf.qp._tolerances import QPTolerances

__all__ = [
    "InfeasibleQPError",
    "QPError",
    "QPInputError",
    "QPSolution",
    "QPSolverError",
    "QPTolerances",
    "UnboundedQPError",
    "solve_qp",
    "solve_qp_arrays",
    "solve_qp_full",
    "tensor_solve",
]
