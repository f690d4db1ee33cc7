"""The classical CBF-CLF-QP: lane keeping (relaxed CLF, eq. 3) with a hard barrier row per obstacle.

    min  0.5 |u - u_ref|_H^2 + 0.5 w slack^2
    s.t. LfV + LgV u + eps V <= slack                                  (CLF, eq. 9: gives way)
         L_f^2 b + L_g L_f b u + (p1 + p2) L_f b + p1 p2 b >= 0       (HOCBF per obstacle: hard)
         |u_a| <= u_a_max,  |u_omega| <= u_omega_max

The barrier is :mod:`attclf.clf.barrier` (its docstring states the assumptions under which the
rows keep the car out of every obstacle). When the hard rows and the actuator box admit no
control, the frame is *barrier-infeasible*: the controller then solves the same QP with the
barrier rows relaxed by one heavily penalised slack (the least-violating control), counts the
frame in ``infeasible_frames`` and sets ``last_infeasible``. It never returns such a control
without saying so.

Two paths, one QP: :meth:`CBFCLFQPController.control` builds it as torch tensors for a batch
(differentiable terms, :func:`attclf.qp.solve_qp`); :meth:`CBFCLFQPController.act`, one frame,
builds it on Python floats (:func:`attclf.clf.lane_keeping_terms` over ``math``,
:func:`attclf.clf.barrier.barrier_terms_one`, :func:`attclf.clf.builder.clf_qp_arrays`) and
solves it on the compiled kernel that ``solve_qp`` picks for it, as the CLF-QP controller does;
its controls equal :meth:`control`'s to round-off. A frame the kernel does not solve (an
infeasible or badly conditioned one) goes through :func:`attclf.qp.solve_qp_arrays`, which
retries, diagnoses and raises as ``solve_qp``; a frame with bad inputs, or too many rows for
the enumeration, runs :meth:`control`, so its errors are that path's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from attclf.clf import CLFQPConfig, clf_qp_problem, lane_keeping_clf, lane_keeping_terms
from attclf.clf.barrier import (
    OBSTACLE_DIM,
    Footprint,
    barrier_terms_one,
    hocbf_constraint,
    hocbf_rows_one,
    inflate,
    inflate_one,
    obstacle_barrier_terms,
)
from attclf.clf.barrier_layer import solve_barrier_qp
from attclf.clf.builder import NUM_ROWS, NUM_VARIABLES, clf_qp_arrays, relaxed_cbf_clf_qp_arrays
from attclf.clf.footprint import barrier_footprint
from attclf.control.base import Observation
from attclf.control.clf_qp import speed_reference, speed_reference_one
from attclf.dynamics import MATH_OPS, VehicleParams
from attclf.qp import InfeasibleQPError, _kernel, solve_qp, solve_qp_arrays
from attclf.qp._inputs import candidate_count
from attclf.qp._tolerances import DEFAULT_TOLERANCES, MAX_CANDIDATES
from attclf.state import CONTROL_DIM, STATE_DIM, D, V

__all__ = ["CBFCLFQPController", "CBFConfig"]


@dataclass(frozen=True)
class CBFConfig:
    """The barrier's constants.

    Attributes:
        p1, p2: linear class-K gains of the HOCBF [1/s] (module docstring): larger lets the car
            come closer before the barrier acts.
        footprint: the car's half-size, the clearance and the barrier's shape, added to each
            obstacle's half-extents (:mod:`attclf.clf.footprint`).
    """

    # Chosen on the obstacle episodes of training-range seeds 0-99 (docs/obstacles.md): the
    # long ellipse moves the car aside at speed where the boxy p = 8 shape made it brake to a
    # near stop and turn hard round the corner; (2, 4) starts avoiding later than (1, 2), so
    # less of the swerve falls more than 15 m from an obstacle.
    p1: float = 2.0
    p2: float = 4.0
    footprint: Footprint = field(default_factory=barrier_footprint)

    def __post_init__(self) -> None:
        for name in ("p1", "p2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CBFConfig.{name} must be positive and finite, got {value!r}")


class CBFCLFQPController:
    """Lane keeping with obstacle barriers on the true state (the classical CBF-CLF-QP).

    Implements :class:`attclf.control.Controller`; reads ``obs.state``, ``obs.kappa`` and
    ``obs.obstacles`` (``(K, 4)`` truths; ``None`` or ``K = 0``: the plain CLF-QP).
    :meth:`act` runs the one-frame float path (module docstring), :meth:`control` the batched
    torch one.

    Attributes:
        infeasible_frames: frames since :meth:`reset` whose hard barrier rows had no solution.
        last_infeasible: whether the last frame was one of them.
        last_solve_ms: time of the last control computation [ms].
    """

    observation = "state"

    def __init__(self, clf: CLFQPConfig = CLFQPConfig(), cbf: CBFConfig = CBFConfig(),
                 params: VehicleParams = VehicleParams()) -> None:
        self.clf, self.cbf, self.params = clf, cbf, params
        self._shape = cbf.footprint.shape
        self._attention = (clf.k1, clf.k2, clf.c1)
        self._H = (clf.H_a, clf.H_omega)
        # act's float path needs the compiled kernel, and solve_qp gives the kernel a frame
        # only while its candidate active sets stay within the enumeration's limit
        self._float_path = _kernel.AVAILABLE
        self._max_kernel_obstacles = 0
        while candidate_count(NUM_ROWS + self._max_kernel_obstacles + 1, NUM_VARIABLES) <= MAX_CANDIDATES:
            self._max_kernel_obstacles += 1
        self._kernel_tol = DEFAULT_TOLERANCES.kernel_args()  # what solve_qp passes the kernel
        self.reset()

    def reset(self) -> None:
        self.infeasible_frames = 0
        self.last_infeasible = False
        self.last_solve_ms = float("nan")

    def control(self, x: Tensor, kappa: Tensor, obstacles: Tensor) -> tuple[Tensor, Tensor]:
        """Batched controls for states ``x (B, 5)``, curvatures ``kappa (B,)`` and obstacle truths
        ``obstacles (B, K, 4)`` (float64).

        Returns:
            ``u (B, 2)`` and ``infeasible (B,)`` bool: the frames whose hard barrier rows admitted
            no control (their ``u`` is the least-violating one).
        """
        if x.ndim != 2 or x.shape[1] != STATE_DIM or kappa.shape != x.shape[:1]:
            raise ValueError(f"expected x (B, 5) and kappa (B,), got {tuple(x.shape)}, {tuple(kappa.shape)}")
        if obstacles.ndim != 3 or obstacles.shape[0] != x.shape[0] or obstacles.shape[2] != OBSTACLE_DIM:
            raise ValueError(f"expected obstacles (B, K, 4), got {tuple(obstacles.shape)}")
        c, B = self.clf, x.shape[0]
        u_ref = speed_reference(x[:, V], c.v_target, c.k_v, self.params)
        terms = lane_keeping_clf(x, kappa, *self._attention, self.params)
        qp = clf_qp_problem(terms, u_ref, c.eps, self.params, (c.H_a, c.H_omega), c.slack_weight)
        infeasible = torch.zeros(B, dtype=torch.bool)
        if obstacles.shape[1] == 0:
            return solve_qp(*qp)[:, :CONTROL_DIM], infeasible
        barrier = obstacle_barrier_terms(x, kappa, inflate(obstacles, self.cbf.footprint), self.params,
                                         shape=self.cbf.footprint.shape)
        G_cbf, h_cbf = hocbf_constraint(barrier, self.cbf.p1, self.cbf.p2)
        z, infeasible = solve_barrier_qp(qp, G_cbf, h_cbf)
        return z[:, :CONTROL_DIM], infeasible

    def act(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        state = np.asarray(obs.state, dtype=np.float64)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"obs.state must have shape ({STATE_DIM},) = (s, d, mu, v, delta), got {state.shape}")
        obstacles = np.zeros((0, OBSTACLE_DIM)) if obs.obstacles is None else np.asarray(obs.obstacles, np.float64)
        if obstacles.ndim != 2 or obstacles.shape[1] != OBSTACLE_DIM:
            raise ValueError(f"obs.obstacles must have shape (K, 4) = (s_o, d_o, half_length, half_width), "
                             f"got {obstacles.shape}")
        found = self._control_one(state, obs.kappa, obstacles) if self._float_path else None
        if found is None:
            u_t, infeasible = self.control(torch.from_numpy(state).unsqueeze(0),
                                           torch.tensor([obs.kappa], dtype=torch.float64),
                                           torch.from_numpy(obstacles).unsqueeze(0))
            u, self.last_infeasible = u_t.reshape(CONTROL_DIM).numpy(), bool(infeasible[0])
        else:
            u, self.last_infeasible = found
        self.infeasible_frames += int(self.last_infeasible)
        self.last_solve_ms = (time.perf_counter() - t0) * 1e3
        return u

    def _control_one(self, state: np.ndarray, kappa: float, obstacles: np.ndarray) -> tuple[np.ndarray, bool] | None:
        """:meth:`control` of one frame on floats: ``(u (2,), infeasible)``, or None where the
        frame must run :meth:`control` (inputs it would refuse, or past the kernel's limit)."""
        x = state.tolist()
        kappa = float(kappa)
        inflated = inflate_one(obstacles.tolist(), self.cbf.footprint)
        P = self.params
        if not (1 - x[D] * kappa >= P.singularity_margin and math.isfinite(kappa) and all(map(math.isfinite, x))
                and len(inflated) <= self._max_kernel_obstacles
                and all(all(map(math.isfinite, row)) and row[2] > 0 and row[3] > 0 for row in inflated)):
            return None
        c = self.clf
        _, d, mu, v, delta = x
        V_, LfV, LgV_v, LgV_delta = lane_keeping_terms(d, mu, v, delta, kappa, *self._attention, P, MATH_OPS)
        u_ref = speed_reference_one(v, c.v_target, c.k_v, P)
        rows = hocbf_rows_one(barrier_terms_one(x, kappa, inflated, P, self._shape), self.cbf.p1, self.cbf.p2)
        qp = clf_qp_arrays(V_, LfV, (LgV_v, LgV_delta), u_ref, c.eps, P, self._H, c.slack_weight, rows)
        found = _kernel.forward(*qp, self._kernel_tol)
        if found[7][0] == _kernel.SOLVED:
            return found[4][0, :CONTROL_DIM].copy(), False
        # Not solved on the kernel: solve_qp's retry, diagnosis and errors, as control() meets them.
        try:
            return solve_qp_arrays(*qp)[0, :CONTROL_DIM], False
        except InfeasibleQPError:
            if not rows:
                raise
        return solve_qp_arrays(*relaxed_cbf_clf_qp_arrays(qp))[0, :CONTROL_DIM], True
