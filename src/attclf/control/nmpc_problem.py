"""The NMPC expert's transcription (:mod:`attclf.control.nmpc` has the problem it solves):
the multiple-shooting NLP built once in CasADi, its decision-vector layout, and the buffer the
controller calls it through."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from attclf.clf.barrier import OBSTACLE_DIM, POWER
from attclf.control.casadi_model import kappa_table, rk4
from attclf.control.nmpc_config import NMPCConfig
from attclf.dynamics import CONTROL_DIM, MU, STATE_DIM, U_A, U_OMEGA, D, S, V, VehicleParams
from attclf.interrupts import interrupts_deferred


@dataclass
class NMPCProblem:
    """The built NLP: its solver, the bounds of its decision vector and constraints, the
    curvature-table window per step and the constraint rows per step."""

    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    window: int
    ng_stage: int


class Workspace:
    """The solver's inputs and outputs as NumPy arrays bound to a CasADi ``FunctionBuffer``.

    Calling the solver with NumPy arrays converts every element to and from ``DM`` (about
    0.5 ms a step for the ~600 numbers in and out); the buffer reads and writes these arrays
    in place. Inputs are refilled completely before every call and outputs copied out after
    it, so nothing here carries state from one step to the next.
    """

    def __init__(self, pb: NMPCProblem) -> None:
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
        with interrupts_deferred():
            self._eval()
        stats = self.buffer.stats()
        if self.buffer.ret() != 0:
            stats["success"] = False
        return stats


# Decision vector layout w = (x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N): stage-interleaved,
# so the KKT matrix is banded; x_0 is pinned to x(t) by its bounds. Constraints g, per k:
# the shooting gap x_{k+1} - RK4(x_k, u_k) (5), the singularity margin at x_{k+1} (1), then one
# collision row per obstacle slot at x_{k+1} (NMPCConfig.max_obstacles).
NXU = STATE_DIM + CONTROL_DIM
P_HEAD = CONTROL_DIM + 1
# An unused obstacle slot: far behind the start of every road, unit size.
NO_OBSTACLE = np.array([-1e4, 0.0, 1.0, 1.0])


def split_plan(w: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Decision vector ``(n_w,)`` to ``X (N+1, 5)``, ``U (N, 2)``."""
    body = w[: N * NXU].reshape(N, NXU)
    X = np.vstack((body[:, :STATE_DIM], w[N * NXU:][None, :]))
    return X, body[:, STATE_DIM:].copy()


def join_plan(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``X (N+1, 5)``, ``U (N, 2)`` to the decision vector ``(n_w,)`` (the inverse of :func:`split_plan`)."""
    return np.concatenate((np.hstack((X[:-1], U)).ravel(), X[-1]))


def window_size(cfg: NMPCConfig, params: VehicleParams) -> int:
    """Curvature samples in each prediction step's table window."""
    # One step of the fastest car (sdot exceeds v by 1/(1 - d kappa) <= 1.25 on a 4 m road with
    # |kappa| <= 0.1), plus the margin
    # on both sides that the solution may move away from the guess the window was placed on.
    reach = 1.3 * params.v_max * cfg.dt + 2 * cfg.kappa_margin
    return int(math.ceil(reach / cfg.kappa_step)) + 2


def build_problem(cfg: NMPCConfig, params: VehicleParams) -> NMPCProblem:
    """The NLP of :mod:`attclf.control.nmpc`'s docstring for ``cfg`` and the car ``params``."""
    N, dt = cfg.N, cfg.dt
    m = window_size(cfg, params)
    w = ca.SX.sym("w", N * NXU + STATE_DIM)
    # p = (u_prev (2), v_target, origins (N), tables (N*m)): step k looks the
    # curvature up in its own window of m samples, kappa(origin_k + j*h), j < m.
    # ... then the grown obstacles (K*4) = (s_o, d_o, a_s, a_d) per slot.
    K = cfg.max_obstacles
    p = ca.SX.sym("p", P_HEAD + N + N * m + K * OBSTACLE_DIM)
    u_prev, v_ref = p[:CONTROL_DIM], p[CONTROL_DIM]
    origins = p[P_HEAD:P_HEAD + N]
    tables = p[P_HEAD + N:P_HEAD + N + N * m]
    obstacles = p[P_HEAD + N + N * m:]

    xs = [w[k * NXU:k * NXU + STATE_DIM] for k in range(N + 1)]
    us = [w[k * NXU + STATE_DIM:(k + 1) * NXU] for k in range(N)]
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
    return NMPCProblem(solver, lbx, ubx, lbg, ubg, m, STATE_DIM + 1 + K)
