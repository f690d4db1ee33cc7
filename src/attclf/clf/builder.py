"""The relaxed CLF-QP of eq. 3 for lane keeping, as the matrices of :func:`attclf.qp.solve_qp`.

Decision variable ``z = (u_a, u_omega, slack)``:

    min   0.5 (u - u_ref)' H (u - u_ref) + 0.5 * slack_weight * slack^2
    s.t.  LfV + LgV u + eps*V <= slack          (the relaxed CLF row, eq. 3 / eq. 9)
          |u_a| <= u_a_max,  |u_omega| <= u_omega_max

so ``n = 3`` variables and ``m = 5`` rows, with ``H = diag(H_a, H_omega)``. The slack keeps
the QP feasible when the CLF row conflicts with the actuator bounds (Sec. 2, "one usually
relaxes the CLF constraint"). The constant ``0.5 u_ref' H u_ref`` is dropped from the cost.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from attclf.clf.lyapunov import CLFTerms
from attclf.dynamics import VehicleParams

__all__ = ["CBF_SLACK_WEIGHT", "CLF_ROW", "NUM_ROWS", "NUM_VARIABLES", "cbf_clf_qp_problem", "clf_qp_arrays",
           "clf_qp_problem", "relaxed_cbf_clf_qp_arrays"]

NUM_VARIABLES = 3
NUM_ROWS = 5
# Row of G holding the CLF constraint; rows 1-4 are the actuator box.
CLF_ROW = 0
# Penalty on the shared barrier slack of the relaxed CBF-CLF-QP: large against the control
# weights, so the least-violating control gives up as little barrier as it can.
CBF_SLACK_WEIGHT = 1e4


def clf_qp_problem(terms: CLFTerms, u_ref: Tensor, eps: Tensor | float, params: VehicleParams = VehicleParams(),
                   H: tuple[float, float] | Tensor = (1.0, 1.0),
                   slack_weight: float | Tensor = 100.0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Build ``(Q, p, G, h)`` of the relaxed CLF-QP (module docstring).

    Args:
        terms: ``V (B,)``, ``LfV (B,)``, ``LgV (B, 2)`` of :func:`attclf.clf.lane_keeping_clf`.
        u_ref: reference control ``(B, 2)`` [m/s^2, rad/s].
        eps: decay rate of ``V`` [1/s], float or ``(B,)``.
        params: actuator bounds ``u_a_max`` [m/s^2], ``u_omega_max`` [rad/s].
        H: control cost weights ``(H_a, H_omega)``, ``(2,)`` or ``(B, 2)``.
        slack_weight: slack penalty, float or ``(B,)``.

    Returns:
        ``Q (B, 3, 3)``, ``p (B, 3)``, ``G (B, 5, 3)``, ``h (B, 5)`` in the dtype of ``V``;
        differentiable w.r.t. every tensor argument.
    """
    V_, LfV, LgV = terms
    if V_.ndim != 1 or LfV.shape != V_.shape or LgV.shape != V_.shape + (2,) or u_ref.shape != LgV.shape:
        raise ValueError(f"expected V (B,), LfV (B,), LgV (B, 2), u_ref (B, 2); got {tuple(V_.shape)}, "
                         f"{tuple(LfV.shape)}, {tuple(LgV.shape)}, {tuple(u_ref.shape)}")
    B, dtype, device = V_.shape[0], V_.dtype, V_.device
    H = torch.as_tensor(H, dtype=dtype, device=device).expand(B, 2)
    w = torch.as_tensor(slack_weight, dtype=dtype, device=device).expand(B)
    eps = torch.as_tensor(eps, dtype=dtype, device=device)
    Q = torch.diag_embed(torch.cat((H, w.unsqueeze(-1)), dim=-1))
    p = torch.cat((-H * u_ref, torch.zeros(B, 1, dtype=dtype, device=device)), dim=-1)
    box = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]],
                       dtype=dtype, device=device)
    clf_row = torch.cat((LgV, -torch.ones(B, 1, dtype=dtype, device=device)), dim=-1)
    G = torch.cat((clf_row.unsqueeze(1), box.expand(B, 4, 3)), dim=1)
    bounds = torch.tensor([params.u_a_max, params.u_a_max, params.u_omega_max, params.u_omega_max],
                          dtype=dtype, device=device)
    h = torch.cat(((-LfV - eps * V_).unsqueeze(-1), bounds.expand(B, 4)), dim=-1)
    return Q, p, G, h


def clf_qp_arrays(V: float, LfV: float, LgV: tuple[float, float], u_ref: tuple[float, float], eps: float,
                  params: VehicleParams = VehicleParams(), H: tuple[float, float] = (1.0, 1.0),
                  slack_weight: float = 100.0, barrier_rows: Sequence[tuple[float, float, float]] = (),
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`clf_qp_problem` of one frame given as Python floats, as NumPy arrays (no gradients);
    with ``barrier_rows``, :func:`cbf_clf_qp_problem` of it (hard rows).

    The same entries with the same float64 arithmetic (``p = -H u_ref``, ``h_0 = -LfV - eps V``),
    laid out as the compiled QP kernel reads them.

    Args:
        V, LfV: the CLF value and drift term; LgV: ``(LgV_a, LgV_omega)``; u_ref
            ``(u_a, u_omega)`` [m/s^2, rad/s]; eps [1/s]; params, H, slack_weight as
            :func:`clf_qp_problem` (floats).
        barrier_rows: ``K`` rows ``(G_a, G_omega, h)`` of ``G_cbf u <= h_cbf``
            (:func:`attclf.clf.barrier.hocbf_rows_one`), appended as rows ``5 .. 5+K-1`` with a
            zero slack column.

    Returns:
        ``Q (1, 3, 3)``, ``p (1, 3)``, ``G (1, 5+K, 3)``, ``h (1, 5+K)``, float64, C-contiguous.
    """
    # flat tuples reshaped: NumPy converts those faster than nested lists
    Q = np.array((H[0], 0.0, 0.0, 0.0, H[1], 0.0, 0.0, 0.0, slack_weight)).reshape(1, NUM_VARIABLES, NUM_VARIABLES)
    p = np.array(((-H[0] * u_ref[0], -H[1] * u_ref[1], 0.0),))
    G_rows: tuple[float, ...] = (LgV[0], LgV[1], -1.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0)
    h_rows: tuple[float, ...] = (-LfV - eps * V, params.u_a_max, params.u_a_max, params.u_omega_max, params.u_omega_max)
    for g_a, g_omega, h_cbf in barrier_rows:
        G_rows += (g_a, g_omega, 0.0)
        h_rows += (h_cbf,)
    G = np.array(G_rows).reshape(1, len(h_rows), NUM_VARIABLES)
    return Q, p, G, np.array((h_rows,))


def cbf_clf_qp_problem(clf_qp: tuple[Tensor, Tensor, Tensor, Tensor], G_cbf: Tensor, h_cbf: Tensor,
                       cbf_slack: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The CLF-QP of :func:`clf_qp_problem` with ``K`` barrier rows appended (rows ``5 .. 5+K-1``).

    The barrier rows are hard: their slack column is zero, so the CLF gives way (its slack
    grows) and the barrier does not. With ``cbf_slack`` a fourth variable ``sigma >= 0``,
    shared by the barrier rows and penalised ``0.5 * CBF_SLACK_WEIGHT * sigma^2``, relaxes them: the
    least-violating control when the hard problem is infeasible (callers count those frames).

    Args:
        clf_qp: ``(Q (B, 3, 3), p (B, 3), G (B, 5, 3), h (B, 5))`` of :func:`clf_qp_problem`.
        G_cbf: ``(B, K, 2)`` and h_cbf ``(B, K)``: ``G_cbf u <= h_cbf`` of
            :func:`attclf.clf.barrier.hocbf_constraint`.
        cbf_slack: add the barrier slack ``sigma`` (``n = 4``, one more row ``-sigma <= 0``).

    Returns:
        ``Q (B, n, n)``, ``p (B, n)``, ``G (B, 5+K(+1), n)``, ``h (B, 5+K(+1))`` with
        ``n = 3`` (``4`` with ``cbf_slack``).
    """
    Q, p, G, h = clf_qp
    B, K = h_cbf.shape
    if G_cbf.shape != (B, K, 2) or G.shape[0] != B:
        raise ValueError(f"expected G_cbf (B, K, 2), h_cbf (B, K) for the CLF-QP's B = {G.shape[0]}; "
                         f"got {tuple(G_cbf.shape)}, {tuple(h_cbf.shape)}")
    zeros = torch.zeros(B, K, 1, dtype=G.dtype, device=G.device)
    rows = torch.cat((G_cbf, zeros), dim=-1)
    if not cbf_slack:
        return Q, p, torch.cat((G, rows), dim=1), torch.cat((h, h_cbf), dim=1)
    Q4 = torch.zeros(B, 4, 4, dtype=Q.dtype, device=Q.device)
    Q4[:, :3, :3] = Q
    Q4[:, 3, 3] = CBF_SLACK_WEIGHT
    p4 = torch.cat((p, torch.zeros(B, 1, dtype=p.dtype, device=p.device)), dim=-1)
    G4 = torch.cat((G, torch.zeros(B, G.shape[1], 1, dtype=G.dtype, device=G.device)), dim=-1)
    rows4 = torch.cat((rows, -torch.ones(B, K, 1, dtype=G.dtype, device=G.device)), dim=-1)
    sigma_row = torch.zeros(B, 1, 4, dtype=G.dtype, device=G.device)
    sigma_row[:, 0, 3] = -1.0
    G_all = torch.cat((G4, rows4, sigma_row), dim=1)
    h_all = torch.cat((h, h_cbf, torch.zeros(B, 1, dtype=h.dtype, device=h.device)), dim=1)
    return Q4, p4, G_all, h_all


def relaxed_cbf_clf_qp_arrays(qp: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The one-frame arrays of :func:`clf_qp_arrays` with ``K`` barrier rows, relaxed as
    :func:`cbf_clf_qp_problem` relaxes them with ``cbf_slack``: the same entries.

    Args:
        qp: ``Q (1, 3, 3)``, ``p (1, 3)``, ``G (1, 5+K, 3)``, ``h (1, 5+K)``.

    Returns:
        ``Q (1, 4, 4)``, ``p (1, 4)``, ``G (1, 5+K+1, 4)``, ``h (1, 5+K+1)``, float64, C-contiguous.
    """
    Q, p, G, h = qp
    m = G.shape[1]
    if Q.shape != (1, NUM_VARIABLES, NUM_VARIABLES) or G.shape[::2] != (1, NUM_VARIABLES) or m < NUM_ROWS:
        raise ValueError(f"expected Q (1, 3, 3) and G (1, 5+K, 3) of clf_qp_arrays, got {Q.shape}, {G.shape}")
    n = NUM_VARIABLES + 1
    Q4 = np.zeros((1, n, n))
    Q4[0, :NUM_VARIABLES, :NUM_VARIABLES] = Q[0]
    Q4[0, -1, -1] = CBF_SLACK_WEIGHT
    G4 = np.zeros((1, m + 1, n))
    G4[0, :m, :NUM_VARIABLES] = G[0]
    G4[0, NUM_ROWS:, -1] = -1.0  # the barrier rows and the last one, -sigma <= 0
    return (Q4, np.concatenate((p, np.zeros((1, 1))), axis=1), G4, np.concatenate((h, np.zeros((1, 1))), axis=1))
