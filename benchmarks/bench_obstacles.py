"""Obstacles: the cost of the barrier rows, side by side with lane keeping in one run.

Two tables, one torch thread:

1. QP step (the control computation of one frame, ``act``, batch 1): the classical CLF-QP
   against the CBF-CLF-QP with two obstacle rows (its default barrier, and the road-aligned
   p = 8 box), on the same states, and once more with the first obstacle near (active barrier
   rows, some infeasible frames); ratio column.
2. NMPC expert: the lane-keeping problem against the one with two obstacle slots and road
   edges, closed loop on ``--roads`` random roads with ``draw_obstacles`` (2 each, 250 steps at
   dt = 0.1 s from the lane centre at 8 m/s): step time, collisions, non-converged steps, the
   largest |d| and whether the car got past the last obstacle.

    .venv/bin/python benchmarks/bench_obstacles.py [--roads 6] [--steps 250] [--only qp|nmpc]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from attclf.clf.footprint import Footprint
from attclf.control.base import Observation
from attclf.control.cbf_clf_qp import CBFCLFQPController, CBFConfig
from attclf.control.clf_qp import CLFQPController
from attclf.control.nmpc import NMPCController
from attclf.control.nmpc_config import NMPCConfig
from attclf.dynamics import plant_step
from attclf.road import Road, RoadConfig
from attclf.sim.obstacles import collides, draw_obstacles

# the road-aligned p = 8 box with gains (1, 2) (docs/obstacles.md), for comparison
BOX = CBFConfig(p1=1.0, p2=2.0, footprint=Footprint())
AVOIDING = NMPCConfig(max_obstacles=2, d_max=3.0, w_d=20.0, wN_d=20.0, w_v=5.0, wN_v=5.0, obstacle_margin=0.5)


def qp_table(n: int) -> None:
    rng = np.random.default_rng(0)
    states = [np.array([0.0, rng.uniform(-1, 1), rng.uniform(-0.2, 0.2), rng.uniform(5, 10), 0.0]) for _ in range(n)]
    obstacles = np.array([[25.0, -1.4, 2.2, 0.9], [60.0, 1.5, 2.5, 1.0]])
    # the first obstacle 8-20 m ahead: barrier rows active, some frames infeasible (the cold path)
    near = [obstacles - [[25.0 - rng.uniform(8, 20), 0, 0, 0]] for _ in range(n)]
    rows = []
    for name, ctrl, obs in (("CLF-QP", CLFQPController(), [None] * n),
                            ("CBF-CLF-QP, 2 obstacles", CBFCLFQPController(), [obstacles] * n),
                            ("  road-aligned p=8 box", CBFCLFQPController(cbf=BOX), [obstacles] * n),
                            ("  first one 8-20 m ahead", CBFCLFQPController(), near)):
        times, flags = [], []
        for x, o in zip(states, obs):
            frame = Observation(state=x, kappa=0.01, obstacles=o)
            t0 = time.perf_counter()
            ctrl.act(frame)
            times.append((time.perf_counter() - t0) * 1e6)
            flags.append(getattr(ctrl, "last_infeasible", False))
        times_a, flags_a = np.array(times), np.array(flags)
        # infeasible frames take the cold path (solve_qp's diagnosis, then the relaxed QP): apart
        splits = ((name, times_a),) if not flags_a.any() else (
            (name, times_a), ("    feasible frames", times_a[~flags_a]), ("    infeasible frames", times_a[flags_a]))
        rows += [(label, float(np.median(ts)), float(np.percentile(ts, 95)), len(ts)) for label, ts in splits]
    print(f"\nQP step, batch 1 ({n} states, median / p95 [us])")
    print(f"{'controller':<26} {'frames':>6} {'median':>8} {'p95':>8} {'ratio':>6}")
    for name, med, p95, frames in rows:
        print(f"{name:<26} {frames:>6d} {med:>8.1f} {p95:>8.1f} {med / rows[0][1]:>6.2f}")


def nmpc_run(cfg: NMPCConfig, seed: int, steps: int, with_obstacles: bool) -> dict:
    road = Road.random(seed, RoadConfig())
    obstacles = draw_obstacles(seed, road)
    ctrl = NMPCController(cfg)
    x = torch.tensor([0.0, 0.0, 0.0, 8.0, 0.0], dtype=torch.float64)
    ms, hit, max_d = [], False, 0.0
    for _ in range(steps):
        obs = Observation(state=x.numpy(), kappa=float(road.kappa_np(x[0].item())), road=road,
                          obstacles=obstacles.truths if with_obstacles else None)
        u = ctrl.act(obs)
        assert ctrl.last_status is not None
        ms.append(ctrl.last_status.step_ms)
        x = plant_step(x, torch.as_tensor(u), cfg.dt, road.kappa)
        hit |= with_obstacles and bool(collides(x.numpy(), obstacles).any())
        max_d = max(max_d, abs(float(x[1])))
    return {"ms": ms, "hit": hit, "fail": ctrl.counters.failures, "max_d": max_d,
            "past": float(x[0]) > obstacles.truths[:, 0].max() + 5}


def nmpc_table(roads: int, steps: int) -> None:
    print(f"\nNMPC expert, {roads} roads x {steps} steps (step time [ms])")
    print(f"{'problem':<30} {'median':>7} {'p95':>7} {'ratio':>6} {'collide':>8} {'no conv':>8} {'max|d|':>7} {'past':>5}")
    base = None
    for name, cfg, obst in (("lane keeping", NMPCConfig(), False), ("2 obstacles + road edges", AVOIDING, True)):
        runs = [nmpc_run(cfg, seed, steps, obst) for seed in range(roads)]
        ms = np.concatenate([r["ms"] for r in runs])
        med = float(np.median(ms))
        base = base or med
        print(f"{name:<30} {med:>7.2f} {np.percentile(ms, 95):>7.2f} {med / base:>6.2f} "
              f"{sum(r['hit'] for r in runs):>8d} {sum(r['fail'] for r in runs):>8d} "
              f"{max(r['max_d'] for r in runs):>7.2f} {sum(r['past'] for r in runs):>2d}/{roads}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roads", type=int, default=6)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--states", type=int, default=300)
    ap.add_argument("--only", choices=("qp", "nmpc"), help="run one table (default both)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.only != "nmpc":
        qp_table(args.states)
    if args.only != "qp":
        nmpc_table(args.roads, args.steps)


if __name__ == "__main__":
    main()
