"""Lower bound on the NMPC benchmark's mean |d|, and where the NMPC's mean |d| comes from.

For each start of ``benchmarks/bench_nmpc.py``'s suite (same roads, same starts) this solves
ONE offline optimal control problem with full knowledge of the road (``--horizon`` K steps of
0.1 s, zero-order hold, the same RK4 model, curvature at the predicted ``s``) that minimizes
``sum_{k<=K} |d_k|`` subject to the car's bounds ``|u_a| <= 7, |u_omega| <= 1,
|delta| <= 0.75, 0 <= v <= 15`` and the singularity margin. The states after K add >= 0, so
``min sum_{k<=K} |d_k| / (T+1)`` bounds the benchmark's mean |d| over the T+1 states of a run
from below: no controller on this plant beats it on these starts. |d| is smoothed as
``sqrt(d^2 + eps^2)``, which overestimates it by at most eps per state; the bound subtracts
``(K+1) eps``. IPOPT returns a local optimum of this non-convex problem (started from
two NMPC runs; the lower optimum counts), so the bound is as good as that optimum is global. ``--speed-band B`` adds ``|v - 8| <= B`` (a controller that must hold
about the target speed); the default leaves the speed free (the loosest, true bound).

It also runs the default NMPC on the same suite and splits its mean |d| into the first
``--recovery`` steps and the rest.

    .venv/bin/python scripts/nmpc_lower_bound.py [--roads 8] [--steps 300] [--speed-band B]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
import torch

from attclf.control.casadi_model import rk4
from attclf.control.nmpc import NMPCConfig, NMPCController
from attclf.dynamics import CONTROL_DIM, STATE_DIM, D, S, V, VehicleParams
from attclf.evaluation.rollout import rollout
from attclf.road import Road

EPS = 1e-3  # smoothing of |d| [m]; IPOPT stalls at 1e-4

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_nmpc import suite_starts  # noqa: E402


def road_kappa_sx(road: Road, s: ca.SX) -> ca.SX:
    """The road's piecewise-linear curvature as a sum of clipped ramps in SX (exact, held beyond the ends)."""
    ks, kk = road.knots_s, road.knots_kappa
    out = kk[0]
    for j in range(len(ks) - 1):
        length = ks[j + 1] - ks[j]
        slope = (kk[j + 1] - kk[j]) / length
        if slope != 0.0:
            out = out + slope * ca.fmin(ca.fmax(s - ks[j], 0), length)
    return out


def lower_bound(road: Road, x0: np.ndarray, steps: int, dt: float, params: VehicleParams, objective: str,
                speed_band: float | None, guess: tuple[np.ndarray, np.ndarray] | None, eps: float) -> dict:
    """Solve the OCP over ``steps`` steps (a local optimum: IPOPT, non-convex dynamics); returns
    ``sum_k |d_k|`` of the solution, the objective ``f`` and the trajectory."""
    opti = ca.Opti()
    X = opti.variable(STATE_DIM, steps + 1)
    U = opti.variable(CONTROL_DIM, steps)
    opti.subject_to(X[:, 0] == x0)

    def kappa(s):
        return road_kappa_sx(road, s)

    # Opti builds MX; a single-step SX Function keeps the graph small.
    xs, us = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", CONTROL_DIM)
    F = ca.Function("F", [xs, us], [rk4(xs, us, dt, kappa, params)])
    kap = ca.Function("kap", [xs], [kappa(xs[S])])
    Fm = F.map(steps)
    opti.subject_to(X[:, 1:] == Fm(X[:, :-1], U))
    opti.subject_to(opti.bounded(-params.u_a_max, U[0, :], params.u_a_max))
    opti.subject_to(opti.bounded(-params.u_omega_max, U[1, :], params.u_omega_max))
    opti.subject_to(opti.bounded(-params.delta_max, X[4, 1:], params.delta_max))
    v_lo, v_hi = params.v_min, params.v_max
    if speed_band is not None:
        v_lo, v_hi = max(v_lo, 8.0 - speed_band), min(v_hi, 8.0 + speed_band)
    opti.subject_to(opti.bounded(v_lo, X[V, 1:], v_hi))
    opti.subject_to(1 - X[D, 1:] * kap.map(steps)(X[:, 1:]) >= params.singularity_margin)
    d = X[D, :]
    if objective == "l1":
        # sum sqrt(d^2 + eps^2) is within (T+1) eps above sum |d| for every trajectory, so
        # its minimum minus (T+1) eps bounds min sum |d| from below (see main).
        opti.minimize(ca.sum2(ca.sqrt(d ** 2 + eps ** 2)))
    else:
        opti.minimize(ca.sumsqr(d))
    if guess is not None:
        opti.set_initial(X, guess[0][:steps + 1].T)
        opti.set_initial(U, guess[1][:steps].T)
    # IPOPT's defaults stall on some starts (the curvature ramps' kinks); try a few settings.
    base = {"print_level": 0, "sb": "yes", "max_iter": 3000, "tol": 1e-9, "acceptable_tol": 1e-7}
    for extra in ({"mu_strategy": "adaptive"}, {}, {"mu_init": 1e-3}):
        opti.solver("ipopt", {"print_time": False, "expand": True}, {**base, **extra})
        try:
            sol = opti.solve()
            break
        except RuntimeError:
            continue
    else:
        return {"status": "failed"}
    Xs = np.asarray(sol.value(X)).T
    return {"sum_d": float(np.abs(Xs[:, D]).sum()), "f": float(sol.value(opti.f)), "X": Xs,
            "U": np.asarray(sol.value(U)).T, "status": opti.stats()["return_status"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--roads", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps of the benchmark run (T)")
    parser.add_argument("--horizon", type=int, default=80,
                        help="steps K of the offline problem; states after K count as |d| >= 0")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--recovery", type=int, default=30, help="steps counted as the recovery")
    parser.add_argument("--speed-band", type=float, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dt, params = 0.1, VehicleParams()
    ctrl = NMPCController(NMPCConfig())
    sharp = NMPCController(NMPCConfig(w_d=30000.0, wN_d=30000.0, w_du_omega=0.01))
    n_states = args.steps + 1
    rows = []
    for seed_road, x0 in zip(range(args.roads), suite_starts(args.roads, args.seed)):
        road = Road.random(seed_road)
        traj = rollout(ctrl, road, x0, steps=args.steps, dt=dt, params=params)
        d = np.abs(traj.x[:, D])
        t0 = time.perf_counter()
        # IPOPT from each guess (the default NMPC's run, and a high-w_d NMPC's run): sum d^2
        # first, then smoothed |d| with eps 1e-2, then EPS; the lowest local optimum counts.
        lb = {"status": "failed"}
        for guess_traj in (traj, rollout(sharp, road, x0, steps=args.steps, dt=dt, params=params)):
            cand = lower_bound(road, x0, args.horizon, dt, params, "l2", args.speed_band,
                               (guess_traj.x, guess_traj.u), EPS)
            for eps in (1e-2, EPS):
                if cand["status"] == "failed":
                    break
                cand = lower_bound(road, x0, args.horizon, dt, params, "l1", args.speed_band,
                                   (cand["X"], cand["U"]), eps)
            if cand["status"] != "failed" and (lb["status"] == "failed" or cand["f"] < lb["f"]):
                lb = cand
        if lb["status"] == "failed":  # |d| >= 0 after the fixed first state: a weaker, still valid bound
            lb = {"f": abs(x0[D]) + args.horizon * EPS, "sum_d": float("nan"),
                  "X": np.concatenate(([x0], np.zeros((args.horizon, STATE_DIM)))), "status": "failed"}
        print(f"road {seed_road}: {lb['status']}", flush=True)
        rows.append({"d0": x0[D], "mu0": x0[2], "nmpc": d.mean(), "nmpc_first": d[:args.recovery + 1].sum() / n_states,
                     "nmpc_rest": d[args.recovery + 1:].sum() / n_states,
                     # sum_{k<=K} |d_k| >= f - (K+1) eps, and states after K add >= 0.
                     "lb": (lb["f"] - (args.horizon + 1) * EPS) / n_states,
                     "lb_traj": lb["sum_d"] / n_states,
                     "lb_first": np.abs(lb["X"][:args.recovery + 1, D]).sum() / n_states,
                     "status": lb["status"], "vmax": lb["X"][:, V].max(), "s": time.perf_counter() - t0})
    band = "free speed (0..15 m/s)" if args.speed_band is None else f"|v - 8| <= {args.speed_band} m/s"
    print(f"{args.roads} roads x {args.steps} steps of {dt} s, starts seed {args.seed}; offline problem over "
          f"{args.horizon} steps, {band}, eps {EPS}")
    print(f"shares of each run's mean |d| [m] over its {n_states} states: 'first' = states 0..{args.recovery}, "
          f"'rest' = the others; LB = lower bound on the whole run's mean |d|")
    head = (f"{'road':>4s} {'d0':>6s} {'mu0':>6s} {'nmpc':>7s} {'first':>7s} {'rest':>7s} | {'LB':>7s} "
            f"{'first':>7s} {'vmax':>5s} {'solve s':>7s} {'status':>16s}")
    print(head)
    for i, r in enumerate(rows):
        print(f"{i:4d} {r['d0']:6.2f} {r['mu0']:6.2f} {r['nmpc']:7.4f} {r['nmpc_first']:7.4f} {r['nmpc_rest']:7.4f} | "
              f"{r['lb']:7.4f} {r['lb_first']:7.4f} {r['vmax']:5.1f} {r['s']:7.1f} {r['status']:>16s}")
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("nmpc", "nmpc_first", "nmpc_rest", "lb", "lb_first")}
    print(f"{'all':>4s} {'':6s} {'':6s} {mean['nmpc']:7.4f} {mean['nmpc_first']:7.4f} {mean['nmpc_rest']:7.4f} | "
          f"{mean['lb']:7.4f} {mean['lb_first']:7.4f}")
    d0_share = float(np.mean([abs(r["d0"]) for r in rows])) / n_states
    print(f"the fixed initial states alone (mean |d0| / {n_states}): {d0_share:.4f} m")


if __name__ == "__main__":
    main()
