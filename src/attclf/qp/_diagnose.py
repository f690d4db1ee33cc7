"""Why a problem was not solved: the error to raise (host-side, the cold path)."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import linprog
from torch import Tensor

from attclf.qp._errors import InfeasibleQPError, QPInputError, QPSolverError
from attclf.qp._ipm import ipm_solve
from attclf.qp._tolerances import QPTolerances

_MAX_LISTED = 10
_MARGIN_RESIDUAL = 1e-6
# status codes of both paths
SOLVED, NOT_FINITE, NOT_PD = 0, 1, 2


def diagnose(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, status: Tensor, residual: Tensor,
             tol: QPTolerances) -> None:
    """Raise the error that explains the failures in ``status (B,)`` (nonzero = not solved).

    Order: non-finite inputs (naming the argument), Q not positive definite, infeasibility
    (confirmed by a linear program, all failing problems at once), else a feasible problem not
    solved to tolerance (naming its relative KKT ``residual (B,)``).
    """
    status = status.cpu()
    bad_finite = [
        f"{name} at batch indices {fmt(nonzero(~torch.isfinite(x).flatten(1).all(1)))}"
        for name, x in (("Q", Q), ("p", p), ("G", G), ("h", h))
        if not bool(torch.isfinite(x).all())
    ]
    if bad_finite:
        raise QPInputError("non-finite values in " + "; ".join(bad_finite), nonzero(status == NOT_FINITE))
    bad_q = nonzero(status == NOT_PD)
    if bad_q:
        raise QPInputError(
            f"Q is not positive definite (or numerically singular) at batch indices {fmt(bad_q)}",
            bad_q,
        )
    unsolved = torch.nonzero(status != SOLVED).flatten()
    margins = infeasibility_margins(G.detach().index_select(0, unsolved.to(G.device)),
                                    h.detach().index_select(0, unsolved.to(G.device)), tol).cpu()
    is_infeasible = margins > tol.infeasible_margin
    infeasible = tuple(unsolved[is_infeasible].tolist())
    failed = tuple(unsolved[~is_infeasible].tolist())
    if infeasible:
        also = f"; not solved to tolerance at batch indices {fmt(failed)}" if failed else ""
        raise InfeasibleQPError(
            f"QP infeasible at batch indices {fmt(infeasible)}: no z satisfies G z <= h "
            f"(smallest possible largest violation of a unit-norm row: {fmt(margins[is_infeasible].tolist())}){also}",
            infeasible,
        )
    res = residual.detach().cpu()[list(failed)]
    raise QPSolverError(
        f"QP not solved to tolerance at batch indices {fmt(failed)}: relative KKT residual "
        f"(primal feasibility, stationarity, dual feasibility, complementarity) {fmt(res.tolist())} "
        f"above {tol.residual:g} (inf: no candidate active set passed the KKT check); "
        "nearly dependent rows or extreme scaling?",
        failed,
    )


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
