"""Why a problem was not solved: the error to raise (host-side, the cold path)."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import linprog
from torch import Tensor

from attclf.qp._errors import InfeasibleQPError, QPInputError, QPSolverError, UnboundedQPError
from attclf.qp._ipm import _RANK, ipm_solve
from attclf.qp._tolerances import QPTolerances

_MAX_LISTED = 10
_MARGIN_RESIDUAL = 1e-6
_EQ_GAP = 1e-9  # relative distance of b from the range of A past round-off
_DESCENT = 1e-9  # relative slope of a direction of unbounded descent
# status codes of both paths
SOLVED, NOT_FINITE, NOT_PD = 0, 1, 2


def diagnose(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, status: Tensor, residual: Tensor,
             tol: QPTolerances, A: Tensor | None = None, b: Tensor | None = None, rows: bool = True) -> None:
    """Raise the error that explains the failures in ``status (B,)`` (nonzero = not solved).

    ``A (B,q,n), b (B,q)`` are the equality rows (None: none); ``rows`` is False when no
    inequality rows were given (G, h are then the stand-in ``0 z <= 1``).
    Order: non-finite inputs (naming the argument), Q not positive definite, inconsistent
    equality rows, infeasibility (confirmed by a linear program, all failing problems at once),
    unboundedness (a feasible direction of descent along which the objective is linear), else a
    feasible problem not solved to tolerance (naming its relative KKT ``residual (B,)``).
    Every message is one line naming the batch indices.
    """
    status = status.cpu()
    eq = A is not None and b is not None and A.shape[1] > 0
    named: tuple[tuple[str, Tensor], ...] = (("Q", Q), ("p", p), ("G", G), ("h", h))
    if A is not None and b is not None and eq:
        named += (("A", A), ("b", b))
    bad_finite = [
        f"{name} at batch indices {fmt(nonzero(~torch.isfinite(x).flatten(1).all(1)))}"
        for name, x in named if not bool(torch.isfinite(x).all())
    ]
    if bad_finite:
        raise QPInputError("non-finite values in " + "; ".join(bad_finite), nonzero(status == NOT_FINITE))
    bad_q = nonzero(status == NOT_PD)
    if bad_q:
        raise QPInputError(
            f"Q is not positive definite (or numerically singular) at batch indices {fmt(bad_q)} "
            "(the enumeration paths need it; path='ipm' takes a positive semidefinite Q)",
            bad_q,
        )
    unsolved = torch.nonzero(status != SOLVED).flatten()
    if eq:
        assert A is not None and b is not None
        gap = equality_gaps(A.detach().index_select(0, unsolved.to(A.device)),
                            b.detach().index_select(0, unsolved.to(A.device))).cpu()
        inconsistent = tuple(unsolved[gap > _EQ_GAP].tolist())
        if inconsistent:
            raise InfeasibleQPError(
                f"QP infeasible at batch indices {fmt(inconsistent)}: the equality rows A z = b are inconsistent "
                f"(dependent rows with incompatible right sides; relative gap {fmt(gap[gap > _EQ_GAP].tolist())})",
                inconsistent)
        Ga, ha = torch.cat([G, A, -A], 1), torch.cat([h, b, -b], 1)
    else:
        Ga, ha = G, h
    margins = infeasibility_margins(Ga.detach().index_select(0, unsolved.to(G.device)),
                                    ha.detach().index_select(0, unsolved.to(G.device)), tol).cpu()
    is_infeasible = margins > tol.infeasible_margin
    infeasible = tuple(unsolved[is_infeasible].tolist())
    failed = tuple(unsolved[~is_infeasible].tolist())
    if infeasible:
        what = " and ".join((["G z <= h"] if rows else []) + (["A z = b"] if eq else []))
        also = f"; not solved to tolerance at batch indices {fmt(failed)}" if failed else ""
        raise InfeasibleQPError(
            f"QP infeasible at batch indices {fmt(infeasible)}: no z satisfies {what} "
            f"(smallest possible largest violation of a unit-norm row: {fmt(margins[is_infeasible].tolist())}){also}",
            infeasible,
        )
    A_eq = A if A is not None and eq else G[:, :0]
    unbounded = tuple(i for i in failed if _unbounded(*(x[i].detach().cpu().numpy().astype(np.float64)
                                                         for x in (Q, p, G, A_eq))))
    if unbounded:
        rest = tuple(i for i in failed if i not in unbounded)
        also = f"; not solved to tolerance at batch indices {fmt(rest)}" if rest else ""
        raise UnboundedQPError(
            f"QP unbounded at batch indices {fmt(list(unbounded))}: the objective decreases without bound along a "
            f"feasible direction d (Q d = 0, p'd < 0){also}",
            unbounded,
        )
    res = residual.detach().cpu()[list(failed)]
    raise QPSolverError(
        f"QP not solved to tolerance at batch indices {fmt(failed)}: relative KKT residual "
        f"(primal feasibility, stationarity, dual feasibility, complementarity) {fmt(res.tolist())} "
        f"above {tol.residual:g} (inf: no candidate active set passed the KKT check); "
        "nearly dependent rows or extreme scaling?",
        failed,
    )


def equality_gaps(A: Tensor, b: Tensor) -> Tensor:
    """How far ``b (B,q)`` is from the range of ``A (B,q,n)``, relative to ``1 + |b|_inf``
    (``(B,)`` float64): above round-off the equality rows are inconsistent."""
    A, b = A.to(torch.float64), b.to(torch.float64)
    U, S, _ = torch.linalg.svd(A, full_matrices=False)
    kept = (S / S.amax(1, keepdim=True).clamp(min=1e-300) > _RANK).to(torch.float64)
    coef = (U.mT @ b[..., None])[..., 0] * kept
    return (b - (U @ coef[..., None])[..., 0]).abs().amax(1) / (1 + b.abs().amax(1))


def _unbounded(Q: np.ndarray, p: np.ndarray, G: np.ndarray, A: np.ndarray) -> bool:
    """Whether a direction ``d`` with ``Q d = 0``, ``G d <= 0``, ``A d = 0`` has ``p'd < 0``
    (then the objective is unbounded below on a nonempty feasible set): the LP
    ``min p'd`` over those with ``|d|_inf <= 1``."""
    n = len(p)
    Q = 0.5 * (Q + Q.T)
    res = linprog(p, A_ub=G, b_ub=np.zeros(len(G)), A_eq=np.vstack([A, Q]), b_eq=np.zeros(len(A) + n),
                  bounds=[(-1.0, 1.0)] * n, method="highs")
    return res.status == 0 and res.fun < -_DESCENT * (1 + np.abs(p).max())


def infeasibility_margins(G: Tensor, h: Tensor, tol: QPTolerances) -> Tensor:
    """``min_z max_i (g_i z - h_i) / |g_i|`` clipped at -1 for a batch ``G (B, m, n), h (B, m)``:
    positive iff no z satisfies ``G z <= h`` (``(B,)`` float64).

    The linear program ``min t  s.t.  G_n z - t <= h_n, t >= -1`` (rows normalised) for the
    whole batch at once by the interior-point path (with ``1e-12 |z|^2`` added to the objective
    so that a rank-deficient ``G`` leaves the Newton systems regular); a problem it does not
    solve to a relative KKT residual of ``_MARGIN_RESIDUAL`` goes to ``scipy.optimize.linprog``.
    """
    B, m, n = G.shape
    f64 = torch.float64
    if B == 0:
        return torch.zeros(0, dtype=f64)
    G, h = G.to(f64), h.to(f64)
    norms = G.norm(dim=2)
    norms = torch.where(norms > 0, norms, 1.0)
    Gn, hn = G / norms[..., None], h / norms
    ones = torch.ones(B, m, 1, dtype=f64, device=G.device)
    Gt = torch.cat([torch.cat([Gn, -ones], 2), torch.cat([G.new_zeros(B, 1, n, dtype=f64), -ones[:, :1]], 2)], 1)
    ht = torch.cat([hn, torch.ones(B, 1, dtype=f64, device=G.device)], 1)
    Q = torch.diag_embed(torch.cat([torch.full((B, n), 1e-12, dtype=f64, device=G.device),
                                    torch.zeros(B, 1, dtype=f64, device=G.device)], 1))
    c = torch.cat([torch.zeros(B, n, dtype=f64, device=G.device), torch.ones(B, 1, dtype=f64, device=G.device)], 1)
    A, b = G.new_zeros(B, 0, n + 1, dtype=f64), G.new_zeros(B, 0, dtype=f64)
    with torch.no_grad():
        x, *_, residual = ipm_solve(Q, c, Gt, ht, A, b, tol)
        # a diagnosis, not a solution: the margin only has to be right to well within its
        # threshold, so a looser check than a solution's
        ok = residual <= _MARGIN_RESIDUAL
    margins = x[:, n].clone()
    for i in torch.nonzero(~ok).flatten().tolist():
        margin = _linprog_margin(G[i].cpu().numpy(), h[i].cpu().numpy())
        margins[i] = math.nan if margin is None else margin
    return margins


def _linprog_margin(G: np.ndarray, h: np.ndarray) -> float | None:
    """One problem's margin by linprog; None if it fails."""
    norms = np.linalg.norm(G, axis=1)
    norms[norms == 0] = 1.0
    m, n = G.shape
    A = np.hstack([G / norms[:, None], -np.ones((m, 1))])
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    res = linprog(cost, A_ub=A, b_ub=h / norms, bounds=[(None, None)] * n + [(-1.0, None)], method="highs")
    return float(res.x[-1]) if res.status == 0 else None


def nonzero(mask: Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in torch.nonzero(mask.cpu()).flatten())


def fmt(values: list | tuple) -> str:
    shown = ", ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in values[:_MAX_LISTED])
    more = f", ... ({len(values)} in all)" if len(values) > _MAX_LISTED else ""
    return f"[{shown}{more}]"
