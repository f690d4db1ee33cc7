"""The NMPC expert: the controller that labels every training frame (paper Sec. 5).

At each step it solves, warm-started from the previous solution,

    min   sum_{k<N} dt * [ w_d d_k^2 + w_mu mu_k^2 + w_v (v_k - v_target)^2
                          + w_u_a u_a,k^2 + w_u_omega u_omega,k^2
                          + w_du_a ((u_a,k - u_a,k-1)/dt)^2 + w_du_omega ((u_omega,k - u_omega,k-1)/dt)^2 ]
          + wN_d d_N^2 + wN_mu mu_N^2 + wN_v (v_N - v_target)^2
    s.t.  x_0 = x(t),  x_{k+1} = RK4(x_k, u_k)            (multiple shooting, eq. 12)
          |u_a| <= u_a_max, |u_omega| <= u_omega_max, |delta_k| <= delta_max, v_min <= v_k <= v_max
          1 - d_k kappa(s_k) >= singularity_margin          (k = 1..N)
          b_j(x_k) >= 0,  |d_k| <= d_max                      (obstacles j, road edges; optional)

with ``u_{-1}`` the control applied last step and ``kappa(s_k)`` the road curvature at the
*predicted* ``s_k``, interpolated from a table of the road ahead (:mod:`casadi_model`).
Weights multiply ``dt`` so the same config means the same continuous-time cost at any ``dt``.

The cost is a sum of squares of functions *linear* in the decision variables, so its Hessian is
constant: the Gauss-Newton Hessian of the SQP variants is that constant matrix (the curvature
of the dynamics is dropped), built once. Every solve that does not converge is a *failure*:
it is counted, the controller falls back to the next control of the last good plan (or, with
none left, gentle braking and zero steering rate), and :attr:`NMPCController.last_status`
says so, so that a dataset never stores an unflagged failed label.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from attclf.clf.barrier import OBSTACLE_DIM, Footprint, inflate
from attclf.control.base import Observation
from attclf.control.nmpc_config import FallbackName, NMPCConfig, NMPCCounters, NMPCStatus
from attclf.control.nmpc_problem import (
    NO_OBSTACLE,
    P_HEAD,
    Workspace,
    build_problem,
    join_plan,
    split_plan,
)
from attclf.dynamics import CONTROL_DIM, STATE_DIM, S, V, VehicleParams
from attclf.interrupts import interrupts_deferred


@dataclass
class _Plan:
    """A converged solution ``X (N+1, 5)``, ``U (N, 2)`` and its multipliers, ``used`` steps ago."""

    X: np.ndarray
    U: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    used: int = 0


_WINDOW_ATTEMPTS = 3


class NMPCController:
    """The NMPC expert behind :class:`attclf.control.Controller`.

    Needs the privileged road preview ``obs.road``. Build once (the CasADi problem is built
    in ``__init__``), ``reset()`` per episode, ``act(obs)`` once every ``config.dt`` seconds.

    Attributes:
        config, params: the problem.
        last_status: :class:`NMPCStatus` of the last ``act`` (``None`` before the first).
        counters: :class:`NMPCCounters` since the last ``reset()``.
        total_counters: :class:`NMPCCounters` since construction.
        last_plan: ``(X (N+1, 5), U (N, 2))`` of the last converged solve, or ``None``.
    """

    observation = "state"  # state and road preview: evaluation runs it without the camera

    def __init__(self, config: NMPCConfig = NMPCConfig(), params: VehicleParams = VehicleParams()) -> None:
        self.config, self.params = config, params
        with interrupts_deferred():
            self._problem = build_problem(config, params)
        self.total_counters = NMPCCounters()
        self.reset()

    def reset(self) -> None:
        # A fresh workspace per controller (shallow copies that call reset() get their own).
        self._ws = Workspace(self._problem)
        self._plan: _Plan | None = None
        self._u_prev = np.zeros(CONTROL_DIM)
        self.counters = NMPCCounters()
        self.last_status: NMPCStatus | None = None

    @property
    def control_period(self) -> float:
        """The step [s] ``act`` must be called at: ``config.dt``, which the predictions assume.
        Closed-loop evaluation refuses a suite with another ``dt``."""
        return self.config.dt

    @property
    def last_plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        return None if self._plan is None else (self._plan.X.copy(), self._plan.U.copy())

    # -- one step ---------------------------------------------------------------------------

    def act(self, obs: Observation) -> np.ndarray:
        """The first control of the optimal plan, shape ``(2,)`` [m/s^2, rad/s]; see :attr:`last_status`."""
        t0 = time.perf_counter()
        if obs.road is None:
            raise ValueError("NMPCController needs the road preview: Observation.road is None")
        x = np.asarray(obs.state, dtype=np.float64)
        if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"Observation.state must be a finite (5,) state, got {obs.state!r}")
        pb, cfg, ws = self._problem, self.config, self._ws
        inp, out = ws.inputs, ws.outputs
        w0, lam_x0, lam_g0 = self._initial_guess(x)
        # Pinning x_0 by bounds rather than an equality row keeps the QP in the OCP form HPIPM
        # reads, and a measured state on the steering stop can never make the problem infeasible.
        inp["lbx"][:], inp["ubx"][:] = pb.lbx, pb.ubx
        inp["lbx"][:STATE_DIM] = inp["ubx"][:STATE_DIM] = x
        p = inp["p"]
        p[:CONTROL_DIM], p[CONTROL_DIM] = self._u_prev, cfg.v_target
        if cfg.max_obstacles:
            p[-cfg.max_obstacles * OBSTACLE_DIM:] = self._obstacle_slots(x, obs.obstacles)
        offsets = cfg.kappa_step * np.arange(pb.window)
        iterations, solve_ms = 0, 0.0
        status_text, cost, success = "not solved", float("nan"), False
        # Each step's curvature window sits on the guess; if the solution's s leaves its
        # window the model saw the wrong road there, so solve again on windows moved to it.
        solves = 0
        for _ in range(_WINDOW_ATTEMPTS):
            solves += 1
            origins = self._window_origins(split_plan(w0, cfg.N)[0][:, S])
            p[P_HEAD:P_HEAD + cfg.N] = origins
            p[P_HEAD + cfg.N:P_HEAD + cfg.N + cfg.N * pb.window] = obs.road.kappa_np(origins[:, None] + offsets).ravel()
            inp["x0"][:] = w0
            if lam_x0 is None:
                inp["lam_x0"][:], inp["lam_g0"][:] = 0.0, 0.0
            else:
                inp["lam_x0"][:], inp["lam_g0"][:] = lam_x0, lam_g0
            t1 = time.perf_counter()
            try:
                stats = ws.solve()
                success = bool(stats.get("success", False))
                status_text = str(stats.get("return_status", "unknown"))
                iterations += int(stats.get("iter_count", 0))
                cost = float(out["f"][0])
            except RuntimeError as err:  # CasADi raises on evaluation errors (e.g. nan in a function)
                success, status_text, cost = False, f"exception: {err}", float("nan")
            solve_ms += (time.perf_counter() - t1) * 1e3
            if not success:
                break
            w = out["x"].copy()
            if not np.all(np.isfinite(w)):
                success, status_text = False, "non-finite solution"
                break
            if self._inside_windows(split_plan(w, cfg.N)[0][:, S], origins):
                break
            success, status_text = False, "curvature window exceeded"
            w0, lam_x0, lam_g0 = w, out["lam_x"].copy(), out["lam_g"].copy()
        fallback: FallbackName
        if success:
            X, U = split_plan(w, cfg.N)
            self._plan = _Plan(X, U, out["lam_x"].copy(), out["lam_g"].copy())
            self._origins = origins
            u, fallback = U[0].copy(), "none"
        else:
            u, fallback = self._fallback(x)
        self._u_prev = u
        status = NMPCStatus(success, status_text, iterations, solves, solve_ms, (time.perf_counter() - t0) * 1e3,
                            fallback, cost)
        self.last_status = status
        self.counters.add(status)
        self.total_counters.add(status)
        return u

    def _obstacle_slots(self, x: np.ndarray, truths: np.ndarray | None) -> np.ndarray:
        """The obstacle parameters ``(K*4,)``: the ``K`` nearest obstacles not yet passed (their
        grown ellipse reaches ``s`` or lies ahead), grown by the footprint and margin; the rest
        of the slots out of reach."""
        K = self.config.max_obstacles
        slots = np.tile(NO_OBSTACLE, (K, 1))
        if truths is None or not len(truths):
            return slots.ravel()
        t = np.asarray(truths, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != OBSTACLE_DIM or not np.all(np.isfinite(t)):
            raise ValueError(f"Observation.obstacles must be finite (K, {OBSTACLE_DIM}), got shape {t.shape}")
        grown = inflate(t, Footprint(margin=self.config.obstacle_margin))
        ahead = grown[grown[:, 0] + grown[:, 2] >= x[S]]
        ahead = ahead[np.argsort(ahead[:, 0] - x[S], kind="stable")][:K]
        slots[:len(ahead)] = ahead
        return slots.ravel()

    def _window_origins(self, s_guess: np.ndarray) -> np.ndarray:
        """Origins ``(N,)`` [m] of the steps' curvature windows, on a road-fixed grid of
        ``kappa_step`` so that a window's samples do not move between solves."""
        h = self.config.kappa_step
        return np.floor((s_guess[:-1] - self.config.kappa_margin) / h) * h

    def _inside_windows(self, s: np.ndarray, origins: np.ndarray) -> bool:
        """Whether each step's ``s_k .. s_{k+1}`` lies within its window ``(N,)``."""
        top = origins + self.config.kappa_step * (self._problem.window - 1)
        return bool(np.all(s[:-1] >= origins) and np.all(s[1:] <= top))

    def _fallback(self, x: np.ndarray) -> tuple[np.ndarray, FallbackName]:
        """The next control of the last good plan, else brake gently with zero steering rate."""
        plan = self._plan
        if plan is not None and plan.used + 1 < self.config.N:
            plan.used += 1
            return plan.U[plan.used].copy(), "shifted_plan"
        self._plan = None
        brake = -min(self.config.brake_decel, self.params.u_a_max) if x[V] > self.params.v_min else 0.0
        return np.array([brake, 0.0]), "safe_default"

    def _initial_guess(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Shift the last good plan (and its multipliers) by the steps since it was made;
        with none, a cold start coasting straight along the road at the current speed."""
        N, dt = self.config.N, self.config.dt
        plan = self._plan
        if plan is None or not self.config.warm_start:
            X = np.tile(x, (N + 1, 1))
            X[:, S] = x[S] + x[V] * dt * np.arange(N + 1)
            return join_plan(X, np.zeros((N, CONTROL_DIM))), None, None
        shift = plan.used + 1
        idx_x = np.minimum(np.arange(N + 1) + shift, N)
        idx_u = np.minimum(np.arange(N) + shift, N - 1)
        X, U = plan.X[idx_x].copy(), plan.U[idx_u]
        X[0] = x
        lam_X, lam_U = split_plan(plan.lam_x, N)
        lam_x = join_plan(lam_X[idx_x], lam_U[idx_u])
        lam_g = plan.lam_g.reshape(N, self._problem.ng_stage)[idx_u].ravel()
        return join_plan(X, U), lam_x, lam_g
