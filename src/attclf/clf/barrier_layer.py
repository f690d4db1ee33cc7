"""The att-CLF QP with a hard barrier row per obstacle, as a differentiable layer.

    min  0.5 |u - u_ref|_H^2 + 0.5 w slack^2
    s.t. LfV + LgV u + eps V <= slack                                  (CLF, eq. 9: relaxed)
         L_f^2 b + L_g L_f b u + (p1 + p2) L_f b + p1 p2 b >= 0       (HOCBF per obstacle: hard)
         |u_a| <= u_a_max,  |u_omega| <= u_omega_max

The CLF's attention ``(k1, k2, c1)`` and each obstacle's class-K gains ``(p1, p2)`` are inputs,
so a network can output both (the att-CLF of Sec. 4.1 with BarrierNet's learned gains). The
barrier and its assumptions are :mod:`attclf.clf.barrier`'s. A frame whose hard rows and the
actuator box admit no control is solved with the barrier rows relaxed by one heavily
penalised slack (:func:`solve_barrier_qp`) and reported in the ``infeasible`` mask: the caller
counts it, the control is never passed off as one that meets the barrier.
"""

from __future__ import annotations

import torch
from torch import Tensor

from attclf.clf.barrier import (
    OBSTACLE_DIM,
    Footprint,
    hocbf_constraint,
    inflate,
    obstacle_barrier_terms,
)
from attclf.clf.builder import NUM_VARIABLES, cbf_clf_qp_problem
from attclf.clf.footprint import barrier_footprint
from attclf.clf.layer import AttCLFQP, AttCLFQPConfig, QPPath
from attclf.qp import InfeasibleQPError, solve_qp
from attclf.state import CONTROL_DIM, STATE_DIM

__all__ = ["AttCLFCBFQP", "solve_barrier_qp"]


def solve_barrier_qp(qp: tuple[Tensor, Tensor, Tensor, Tensor], G_cbf: Tensor, h_cbf: Tensor,
                     path: QPPath = "auto") -> tuple[Tensor, Tensor]:
    """The CLF-QP ``qp`` (:func:`attclf.clf.clf_qp_problem`, ``B`` frames) with the hard barrier
    rows ``G_cbf (B, K, 2) u <= h_cbf (B, K)``.

    Returns:
        ``z (B, 3)`` = ``(u_a, u_omega, CLF slack)`` and ``infeasible (B,)`` bool: the frames
        whose hard rows admitted no control, solved with the rows relaxed
        (:func:`attclf.clf.builder.cbf_clf_qp_problem` with ``cbf_slack``). Differentiable
        in every input either way.
    """
    B = qp[3].shape[0]
    infeasible = torch.zeros(B, dtype=torch.bool, device=qp[3].device)
    try:
        return solve_qp(*cbf_clf_qp_problem(qp, G_cbf, h_cbf), path=path)[:, :NUM_VARIABLES], infeasible
    except InfeasibleQPError as exc:
        infeasible[list(exc.indices)] = True
    z = torch.empty(B, NUM_VARIABLES, dtype=qp[3].dtype, device=qp[3].device)
    ok = ~infeasible
    if ok.any():
        sub = tuple(t[ok] for t in qp)
        z[ok] = solve_qp(*cbf_clf_qp_problem(sub, G_cbf[ok], h_cbf[ok]), path=path)[:, :NUM_VARIABLES]  # type: ignore[arg-type]
    sub = tuple(t[infeasible] for t in qp)
    relaxed = cbf_clf_qp_problem(sub, G_cbf[infeasible], h_cbf[infeasible], cbf_slack=True)  # type: ignore[arg-type]
    z[infeasible] = solve_qp(*relaxed, path=path)[:, :NUM_VARIABLES]
    return z, infeasible


class AttCLFCBFQP(AttCLFQP):
    """:class:`AttCLFQP` with a hard HOCBF row per obstacle (module docstring).

    Args:
        config: the CLF-QP's constants, bounds, path and checks (:class:`AttCLFQPConfig`).
        footprint: the car's half-size, the clearance each obstacle is grown by
            (:func:`attclf.clf.barrier.inflate`) and the barrier's shape; default the classical
            CBF-CLF-QP's (:func:`attclf.clf.footprint.barrier_footprint`).
    """

    def __init__(self, config: AttCLFQPConfig = AttCLFQPConfig(), footprint: Footprint | None = None) -> None:
        super().__init__(config)
        self.footprint = barrier_footprint() if footprint is None else footprint

    def forward_barrier(self, x: Tensor, kappa: Tensor, attention: Tensor, u_ref: Tensor, obstacles: Tensor,
                        gains: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The QP of every frame, over any leading shape ``(...)``.

        Args:
            x: ``(..., 5)`` = ``(s, d, mu, v, delta)``; kappa ``(...)`` [1/m]; attention
                ``(..., 3)`` = ``(k1, k2, c1)``; u_ref ``(..., 2)``: as :meth:`AttCLFQP.forward`.
            obstacles: ``(..., K, 4)`` = ``(s_o, d_o, half_length, half_width)`` [m] in the frame
                of ``x`` (``s_o`` on the same arc length as ``x``'s ``s``), before the footprint.
            gains: ``(..., K, 2)`` = ``(p1, p2)`` [1/s], positive.

        Returns:
            ``u (..., 2)``, the CLF ``slack (...)`` in ``x``'s dtype and ``infeasible (...)`` bool.
        """
        lead = x.shape[:-1]
        K = obstacles.shape[-2] if obstacles.ndim >= 2 else -1
        if (x.shape[-1:] != (STATE_DIM,) or obstacles.shape != lead + (K, OBSTACLE_DIM)
                or gains.shape != lead + (K, 2)):
            raise ValueError(f"AttCLFCBFQP expects x (..., 5), obstacles (..., K, 4), gains (..., K, 2) of one "
                             f"leading shape; got {tuple(x.shape)}, {tuple(obstacles.shape)}, {tuple(gains.shape)}")
        qp, x_, kappa_ = self._clf_problem(x, kappa, attention, u_ref)
        n, dt, cfg = lead.numel(), self.dtype, self.config
        grown = inflate(obstacles.reshape(n, K, OBSTACLE_DIM).to(dt), self.footprint)
        if cfg.check:  # (the state and the singularity are checked above)
            with torch.no_grad():
                if not bool(torch.isfinite(grown).all() & (grown[..., 2:] > 0).all()):
                    raise ValueError("att-CLF + CBF QP: obstacles must be finite with positive half-extents")
        barrier = obstacle_barrier_terms(x_, kappa_, grown, cfg.vehicle, check=False, shape=self.footprint.shape)
        g = gains.reshape(n, K, 2).to(dt)
        G_cbf, h_cbf = hocbf_constraint(barrier, g[..., 0], g[..., 1])
        z, infeasible = solve_barrier_qp(qp, G_cbf, h_cbf, path=cfg.qp_path)
        z = z.to(x.dtype)
        return (z[:, :CONTROL_DIM].reshape(*lead, CONTROL_DIM), z[:, CONTROL_DIM].reshape(lead),
                infeasible.reshape(lead))
