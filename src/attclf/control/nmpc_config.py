"""The NMPC expert's configuration and the per-step status it reports (no CasADi needed).

The problem these configure is written out in :mod:`attclf.control.nmpc`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

SolverName = Literal["sqp-qrqp", "sqp-hpipm", "ipopt"]
FallbackName = Literal["none", "shifted_plan", "safe_default"]


@dataclass(frozen=True)
class NMPCConfig:
    """The NMPC expert's problem and solver.

    Attributes:
        N: horizon length in steps; the horizon is ``N * dt`` [s].
        dt: control and prediction step [s]; must match the step the controller is run at.
        v_target: speed to hold [m/s].
        w_d: stage weight on the lateral offset d [1/(m^2 s)].
        w_mu: stage weight on the heading error mu [1/(rad^2 s)].
        w_v: stage weight on the speed error [s/m^2].
        w_u_a: stage weight on u_a.
        w_u_omega: stage weight on u_omega.
        w_du_a: stage weight on the rate of u_a.
        w_du_omega: stage weight on the rate of u_omega.
        wN_d: terminal weight on d [1/m^2].
        wN_mu: terminal weight on mu [1/rad^2].
        wN_v: terminal weight on the speed error [s^2/m^2].
        kappa_step: spacing of the curvature tables the road ahead is given as [m].
        kappa_margin: how far [m] the predicted ``s`` of a step may move from the guess its
            curvature window was placed on; a solution outside is re-solved on new windows.
        solver: ``sqp-qrqp`` (SQP, Gauss-Newton Hessian, CasADi's sparse active-set QP qrqp),
            ``sqp-hpipm`` (the same SQP with the interior-point OCP QP solver HPIPM) or
            ``ipopt`` (exact Hessian, warm-started primal and dual).
        max_iter: most SQP (or IPOPT) iterations per step; more is a failure.
        tol: primal and dual convergence tolerance of the SQP (``tol`` of IPOPT). From the
            warm start 1e-4 needs ~1.2 SQP iterations a step instead of ~2.1 at 1e-6, and moves
            the applied control by at most 1e-5 (docs/nmpc.md).
        warm_start: start each solve from the previous plan, shifted by one step.
        jit: compile the problem's functions to C at build time (needs a C compiler on the
            PATH; ~45 s once; measured no faster than the SX virtual machine here, docs/nmpc.md).
        brake_decel: the safe default's deceleration [m/s^2], used when a solve fails and no
            plan is left to follow.
        max_obstacles: obstacle slots of the problem (0: the lane-keeping expert). Each slot is
            one collision constraint per predicted state, ``b(x_k) >= 0`` with the ellipse of
            :mod:`attclf.clf.barrier` grown by the car's footprint and ``obstacle_margin``;
            ``Observation.obstacles`` fills the slots (unused ones are placed out of reach).
        obstacle_margin: clearance the plan keeps from every obstacle beyond touching [m].
        d_max: road edges for the plan, ``|d_k| <= d_max`` [m] (0: none). Used with
            obstacles: swerving stays on the road.
    """

    N: int = 20
    dt: float = 0.1
    v_target: float = 8.0
    w_d: float = 1000.0
    w_mu: float = 5.0
    w_v: float = 1.0
    w_u_a: float = 0.05
    w_u_omega: float = 0.5
    w_du_a: float = 0.01
    w_du_omega: float = 0.3
    wN_d: float = 1000.0
    wN_mu: float = 5.0
    wN_v: float = 1.0
    kappa_step: float = 0.5
    kappa_margin: float = 1.0
    solver: SolverName = "sqp-qrqp"
    max_iter: int = 30
    tol: float = 1e-4
    warm_start: bool = True
    jit: bool = False
    brake_decel: float = 1.0
    max_obstacles: int = 0
    obstacle_margin: float = 0.3
    d_max: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.max_obstacles, int) and 0 <= self.max_obstacles <= 8):
            raise ValueError(f"NMPCConfig.max_obstacles must be an integer in [0, 8], got {self.max_obstacles!r}")
        if not (math.isfinite(self.obstacle_margin) and self.obstacle_margin >= 0):
            raise ValueError(f"NMPCConfig.obstacle_margin must be finite and >= 0, got {self.obstacle_margin!r}")
        if not (math.isfinite(self.d_max) and self.d_max >= 0):
            raise ValueError(f"NMPCConfig.d_max must be finite and >= 0 (0: no road edges), got {self.d_max!r}")
        if not (isinstance(self.N, int) and self.N >= 1):
            raise ValueError(f"NMPCConfig.N must be an integer >= 1, got {self.N!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"NMPCConfig.max_iter must be an integer >= 1, got {self.max_iter!r}")
        for name in ("dt", "kappa_step", "kappa_margin", "tol"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"NMPCConfig.{name} must be positive and finite, got {value!r}")
        for name in ("w_d", "w_mu", "w_v", "w_u_a", "w_u_omega", "w_du_a", "w_du_omega", "wN_d", "wN_mu",
                     "wN_v", "brake_decel"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"NMPCConfig.{name} must be non-negative and finite, got {value!r}")
        if not (self.w_u_a > 0 and self.w_u_omega > 0):
            # A zero control weight leaves the QP's Hessian singular in u wherever a bound is inactive.
            raise ValueError(f"NMPCConfig needs w_u_a > 0 and w_u_omega > 0, got {self.w_u_a!r}, {self.w_u_omega!r}")
        if not math.isfinite(self.v_target):
            raise ValueError(f"NMPCConfig.v_target must be finite, got {self.v_target!r}")
        if self.solver not in ("sqp-qrqp", "sqp-hpipm", "ipopt"):
            raise ValueError(f"NMPCConfig.solver must be 'sqp-qrqp', 'sqp-hpipm' or 'ipopt', got {self.solver!r}")

    @property
    def horizon(self) -> float:
        """``N * dt`` [s]."""
        return self.N * self.dt


@dataclass(frozen=True)
class NMPCStatus:
    """What happened in one :meth:`NMPCController.act` call; the label's status in a dataset.

    Attributes:
        success: the solver converged and its first control was applied.
        return_status: the solver's own status string (e.g. ``Solve_Succeeded``,
            ``Maximum_Iterations_Exceeded``), or the exception text when it raised.
        iterations: SQP (or IPOPT) iterations of this step, over all its solves.
        solves: solver calls of this step: 1, or more when the solution left its curvature
            windows and was solved again on moved windows.
        solve_ms: wall time of the solver call [ms].
        step_ms: wall time of the whole step, parameter packing included [ms].
        fallback: ``none`` (the solution was used), ``shifted_plan`` (the next control of the
            last good plan) or ``safe_default`` (gentle braking, zero steering rate).
        cost: objective value of the returned iterate (nan when the solver raised).
    """

    success: bool
    return_status: str
    iterations: int
    solves: int
    solve_ms: float
    step_ms: float
    fallback: FallbackName
    cost: float


@dataclass
class NMPCCounters:
    """Step and failure counts.

    Attributes:
        steps: calls of ``act``.
        failures: steps whose solve did not converge.
        shifted_plan: failures answered with the shifted previous plan.
        safe_default: failures answered with the safe default action.
    """

    steps: int = 0
    failures: int = 0
    shifted_plan: int = 0
    safe_default: int = 0

    def add(self, status: NMPCStatus) -> None:
        self.steps += 1
        self.failures += int(not status.success)
        self.shifted_plan += int(status.fallback == "shifted_plan")
        self.safe_default += int(status.fallback == "safe_default")


def avoiding_nmpc(base: NMPCConfig, slots: int) -> NMPCConfig:
    """The NMPC expert's :class:`~attclf.control.nmpc_config.NMPCConfig` ``base`` for roads with
    obstacles: ``slots`` obstacle slots, and the weights that make it pass them (docs/obstacles.md).

    With the lane-keeping weights (``w_d = 1000``, ``w_v = 1``) its optimum is to stop behind a
    parked car; a softer pull to the centre and a firmer hold on the speed make it pass. The
    margin was chosen on 20 obstacle episodes of training-range seeds (0-19, not the held-out
    suite): 0.5 m passed 75 % of the obstacles, 0.4 m 80 %, both without a collision; 0.3 m hit
    one. ``d_max`` keeps the planned centre 0.2 m inside the 4 m lane (``|d| > 2`` m is an
    intervention).
    """
    return replace(base, max_obstacles=slots, w_d=20.0, wN_d=20.0, w_v=5.0, wN_v=5.0, obstacle_margin=0.4, d_max=1.8)
