"""Why a problem was not solved: the error to raise (host-side, the cold path)."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linprog
from torch import Tensor

from attclf.qp._errors import InfeasibleQPError, QPInputError, QPSolverError
from attclf.qp._tolerances import QPTolerances

_MAX_LISTED = 10
# status codes of both paths
SOLVED, NOT_FINITE, NOT_PD = 0, 1, 2


def diagnose(Q: Tensor, p: Tensor, G: Tensor, h: Tensor, status: Tensor, tol: QPTolerances) -> None:
    """Raise the error that explains the failures in ``status (B,)`` (nonzero = not solved).

    Order: non-finite inputs (naming the argument), Q not positive definite, infeasibility
    (confirmed by a linear program), else a numerical failure of a feasible problem.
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
    infeasible, margins, failed = [], [], []
    for i in nonzero(status != SOLVED):
        margin = _infeasibility_margin(G[i].detach().cpu().double().numpy(), h[i].detach().cpu().double().numpy())
        if margin is not None and margin > tol.infeasible_margin:
            infeasible.append(i)
            margins.append(margin)
        else:
            failed.append(i)
    if infeasible:
        also = f"; numerical failure at batch indices {fmt(failed)}" if failed else ""
        raise InfeasibleQPError(
            f"QP infeasible at batch indices {fmt(infeasible)}: no z satisfies G z <= h "
            f"(smallest possible largest violation of a unit-norm row: {fmt(margins)}){also}",
            tuple(infeasible),
        )
    raise QPSolverError(
        f"no candidate active set passed the KKT check at batch indices {fmt(failed)} "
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


def nonzero(mask: Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in torch.nonzero(mask.cpu()).flatten())


def fmt(values: list | tuple) -> str:
    shown = ", ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in values[:_MAX_LISTED])
    more = f", ... ({len(values)} in all)" if len(values) > _MAX_LISTED else ""
    return f"[{shown}{more}]"
