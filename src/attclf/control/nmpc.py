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

import contextlib
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from attclf.clf.barrier import OBSTACLE_DIM, POWER, Footprint, inflate
from attclf.control.base import Observation
from attclf.control.casadi_model import kappa_table, rk4
from attclf.control.nmpc_config import FallbackName, NMPCConfig, NMPCCounters, NMPCStatus
from attclf.dynamics import CONTROL_DIM, MU, STATE_DIM, U_A, U_OMEGA, D, S, V, VehicleParams


@dataclass
class _Plan:
    """A converged solution ``X (N+1, 5)``, ``U (N, 2)`` and its multipliers, ``used`` steps ago."""

    X: np.ndarray
    U: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    used: int = 0


@dataclass
class _Problem:
    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    window: int
    ng_stage: int


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT back while CasADi runs and deliver it afterwards.

    CasADi runs Python's signal handlers from inside a solve or a build and then clears the
    ``KeyboardInterrupt`` they raise, so a Ctrl-C there would be lost. Here the handler only
    records the signal; the previous handler runs once CasADi has returned. Outside the main
    thread, or where SIGINT is ignored or left to the OS, nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if not callable(previous):
        yield
        return
    pending: list = []
    signal.signal(signal.SIGINT, lambda signum, frame: pending.append(frame))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if pending:
        previous(signal.SIGINT, pending[0])


class _Workspace:
    """The solver's inputs and outputs as NumPy arrays bound to a CasADi ``FunctionBuffer``.

    Calling the solver with NumPy arrays converts every element to and from ``DM`` (about
    0.5 ms a step for the ~600 numbers in and out); the buffer reads and writes these arrays
    in place. Inputs are refilled completely before every call and outputs copied out after
    it, so nothing here carries state from one step to the next.
    """

    def __init__(self, pb: _Problem) -> None:
        f = pb.solver
        self.inputs = {f.name_in(i): np.zeros(f.size1_in(i)) for i in range(f.n_in())}
        self.outputs = {f.name_out(i): np.zeros(f.size1_out(i)) for i in range(f.n_out())}
        self.inputs["lbg"][:], self.inputs["ubg"][:] = pb.lbg, pb.ubg
        self.buffer, self._eval = f.buffer()
        # (casadi's stub asks for a size the binding reads from the buffer, and for a Buffer
        # where it takes any memoryview)
        for i, a in enumerate(self.inputs.values()):
            self.buffer.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]
        for i, a in enumerate(self.outputs.values()):
            self.buffer.set_res(i, memoryview(a))  # type: ignore[call-arg, arg-type]

    def solve(self) -> dict:
        """Run the solver on :attr:`inputs`; returns its stats (``success`` false if it returned an error)."""
        with _interrupts_deferred():
            self._eval()
        stats = self.buffer.stats()
        if self.buffer.ret() != 0:
            stats["success"] = False
        return stats


# Decision vector layout w = (x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N): stage-interleaved,
# so the KKT matrix is banded; x_0 is pinned to x(t) by its bounds. Constraints g, per k:
# the shooting gap x_{k+1} - RK4(x_k, u_k) (5), the singularity margin at x_{k+1} (1), then one
# collision row per obstacle slot at x_{k+1} (NMPCConfig.max_obstacles).
_NXU = STATE_DIM + CONTROL_DIM
_P_HEAD = CONTROL_DIM + 1
# An unused obstacle slot: far behind the start of every road, unit size.
_NO_OBSTACLE = np.array([-1e4, 0.0, 1.0, 1.0])
_WINDOW_ATTEMPTS = 3


def _split(w: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Decision vector ``(n_w,)`` to ``X (N+1, 5)``, ``U (N, 2)``."""
    body = w[: N * _NXU].reshape(N, _NXU)
    X = np.vstack((body[:, :STATE_DIM], w[N * _NXU:][None, :]))
    return X, body[:, STATE_DIM:].copy()


def _join(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    return np.concatenate((np.hstack((X[:-1], U)).ravel(), X[-1]))


def _window_size(cfg: NMPCConfig, params: VehicleParams) -> int:
    # One step of the fastest car (sdot exceeds v by 1/(1 - d kappa) <= 1.25 on a 4 m road with
    # |kappa| <= 0.1), plus the margin
    # on both sides that the solution may move away from the guess the window was placed on.
    reach = 1.3 * params.v_max * cfg.dt + 2 * cfg.kappa_margin
    return int(math.ceil(reach / cfg.kappa_step)) + 2


def _build(cfg: NMPCConfig, params: VehicleParams) -> _Problem:
    N, dt = cfg.N, cfg.dt
    m = _window_size(cfg, params)
    w = ca.SX.sym("w", N * _NXU + STATE_DIM)
    # p = (u_prev (2), v_target, origins (N), tables (N*m)): step k looks the
    # curvature up in its own window of m samples, kappa(origin_k + j*h), j < m.
    # ... then the grown obstacles (K*4) = (s_o, d_o, a_s, a_d) per slot.
    K = cfg.max_obstacles
    p = ca.SX.sym("p", _P_HEAD + N + N * m + K * OBSTACLE_DIM)
    u_prev, v_ref = p[:CONTROL_DIM], p[CONTROL_DIM]
    origins = p[_P_HEAD:_P_HEAD + N]
    tables = p[_P_HEAD + N:_P_HEAD + N + N * m]
    obstacles = p[_P_HEAD + N + N * m:]

    xs = [w[k * _NXU:k * _NXU + STATE_DIM] for k in range(N + 1)]
    us = [w[k * _NXU + STATE_DIM:(k + 1) * _NXU] for k in range(N)]
    residuals = []  # r with cost = sum r^2; each r is linear in w
    g = []
    u_last = u_prev
    sq = math.sqrt(dt)
    for k in range(N):
        x, u = xs[k], us[k]

        def kappa_fn(s, k=k):
            return kappa_table(s, origins[k], cfg.kappa_step, tables[k * m:(k + 1) * m])

        residuals += [sq * math.sqrt(cfg.w_d) * x[D], sq * math.sqrt(cfg.w_mu) * x[MU],
                      sq * math.sqrt(cfg.w_v) * (x[V] - v_ref),
                      sq * math.sqrt(cfg.w_u_a) * u[U_A], sq * math.sqrt(cfg.w_u_omega) * u[U_OMEGA],
                      sq * math.sqrt(cfg.w_du_a) * (u[U_A] - u_last[U_A]) / dt,
                      sq * math.sqrt(cfg.w_du_omega) * (u[U_OMEGA] - u_last[U_OMEGA]) / dt]
        u_last = u
        nxt = xs[k + 1]
        g.append(nxt - rk4(x, u, dt, kappa_fn, params))
        g.append(1 - nxt[D] * kappa_fn(nxt[S]))
        for j in range(K):
            s_o, d_o, a_s, a_d = (obstacles[j * OBSTACLE_DIM + i] for i in range(OBSTACLE_DIM))
            # b of attclf.clf.barrier; the 1e-12 keeps the root differentiable at the centre.
            norm_p = ((nxt[S] - s_o) / a_s) ** POWER + ((nxt[D] - d_o) / a_d) ** POWER + 1e-12
            g.append(norm_p ** (1.0 / POWER) - 1)
    xN = xs[N]
    residuals += [math.sqrt(cfg.wN_d) * xN[D], math.sqrt(cfg.wN_mu) * xN[MU],
                  math.sqrt(cfg.wN_v) * (xN[V] - v_ref)]
    r = ca.vertcat(*residuals)
    f = ca.sumsqr(r)
    g_all = ca.vertcat(*g)

    inf = np.inf
    d_max = cfg.d_max or inf
    x_lo = np.array([-inf, -d_max, -inf, params.v_min, -params.delta_max])
    x_hi = np.array([inf, d_max, inf, params.v_max, params.delta_max])
    u_lo = np.array([-params.u_a_max, -params.u_omega_max])
    u_hi = -u_lo
    # x_0's bounds are set to x(t) at each step (see act).
    lbx = np.concatenate([np.concatenate((x_lo, u_lo)) for k in range(N)] + [x_lo])
    ubx = np.concatenate([np.concatenate((x_hi, u_hi)) for k in range(N)] + [x_hi])
    lbg = np.tile(np.r_[np.zeros(STATE_DIM), params.singularity_margin, np.zeros(K)], N)
    ubg = np.tile(np.r_[np.zeros(STATE_DIM), inf, np.full(K, inf)], N)

    nlp = {"x": w, "p": p, "f": f, "g": g_all}
    common: dict[str, Any] = {"print_time": False}
    if cfg.jit:
        # Compiles the NLP's functions (mostly the constraint Jacobian) to C with the system
        # compiler; CasADi's SX virtual machine is otherwise about half the solve time.
        common.update(jit=True, compiler="shell", jit_options={"flags": ["-O1"], "verbose": False})
    if cfg.solver == "ipopt":
        opts: dict[str, Any] = {**common, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": cfg.tol,
                                    "warm_start_init_point": "yes" if cfg.warm_start else "no",
                                    "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                                    "warm_start_slack_bound_push": 1e-9, "mu_init": 1e-3 if cfg.warm_start else 0.1}}
        solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
    else:
        # Gauss-Newton: Hessian of the Lagrangian ~ lam_f * 2 J_r' J_r, constant here.
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g_all.numel())
        J = ca.jacobian(r, w)
        H = lam_f * 2 * ca.mtimes(J.T, J)
        hess = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [H],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        qp = "qrqp" if cfg.solver == "sqp-qrqp" else "hpipm"
        qp_opts = ({"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
                   if qp == "qrqp" else {"error_on_fail": False, "hpipm": {"mode": "speed", "iter_max": 50}})
        opts = {**common, "qpsol": qp, "qpsol_options": qp_opts, "hess_lag": hess,
                "max_iter": cfg.max_iter, "tol_pr": cfg.tol, "tol_du": cfg.tol,
                "print_header": False, "print_iteration": False, "print_status": False,
                "error_on_fail": False}
        solver = ca.nlpsol("nmpc", "sqpmethod", nlp, opts)
    return _Problem(solver, lbx, ubx, lbg, ubg, m, STATE_DIM + 1 + K)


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
        with _interrupts_deferred():
            self._problem = _build(config, params)
        self.total_counters = NMPCCounters()
        self.reset()

    def reset(self) -> None:
        # A fresh workspace per controller (shallow copies that call reset() get their own).
        self._ws = _Workspace(self._problem)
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
            origins = self._window_origins(_split(w0, cfg.N)[0][:, S])
            p[_P_HEAD:_P_HEAD + cfg.N] = origins
            p[_P_HEAD + cfg.N:_P_HEAD + cfg.N + cfg.N * pb.window] = obs.road.kappa_np(origins[:, None] + offsets).ravel()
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
            if self._inside_windows(_split(w, cfg.N)[0][:, S], origins):
                break
            success, status_text = False, "curvature window exceeded"
            w0, lam_x0, lam_g0 = w, out["lam_x"].copy(), out["lam_g"].copy()
        fallback: FallbackName
        if success:
            X, U = _split(w, cfg.N)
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
        slots = np.tile(_NO_OBSTACLE, (K, 1))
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
            return _join(X, np.zeros((N, CONTROL_DIM))), None, None
        shift = plan.used + 1
        idx_x = np.minimum(np.arange(N + 1) + shift, N)
        idx_u = np.minimum(np.arange(N) + shift, N - 1)
        X, U = plan.X[idx_x].copy(), plan.U[idx_u]
        X[0] = x
        lam_X, lam_U = _split(plan.lam_x, N)
        lam_x = _join(lam_X[idx_x], lam_U[idx_u])
        lam_g = plan.lam_g.reshape(N, self._problem.ng_stage)[idx_u].ravel()
        return _join(X, U), lam_x, lam_g
