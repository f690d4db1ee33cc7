"""NMPC expert: step time and closed-loop lane-keeping accuracy, per solver variant.

Suite: ``--roads`` random roads (``Road.random(seed)``, seeds 0..), one 300-step run each from
a perturbed start (d0 ~ U(-1.5, 1.5) m, mu0 ~ U(-0.3, 0.3) rad, v0 = 8 m/s, delta0 = 0; the
starts are drawn from ``--seed``), plant ``attclf.dynamics.plant_step`` at dt = 0.1 s.
Mean |d| is over all states of all runs; "settled" is the mean over t >= 5 s, after the
recovery from the start offset. One thread, as a control step runs in deployment.

    .venv/bin/python benchmarks/bench_nmpc.py [--roads 8] [--steps 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from attclf.control.nmpc import NMPCConfig, NMPCController
from attclf.road import Road
from attclf.rollout import rollout

PAPER_ANCHOR = {"name": "paper NMPC (2080Ti + Ryzen, VISTA)", "median_ms": 818.0, "mean_d": 0.011}


def suite_starts(n: int, seed: int) -> list[np.ndarray]:
    """``n`` perturbed starts ``(5,)`` on the lead-in of each road."""
    rng = np.random.default_rng(seed)
    return [np.array([0.0, rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3), 8.0, 0.0]) for _ in range(n)]


def run_suite(config: NMPCConfig, n_roads: int, steps: int, seed: int) -> dict:
    """Closed-loop runs of one configuration; returns the table row."""
    t0 = time.perf_counter()
    ctrl = NMPCController(config)
    build_s = time.perf_counter() - t0
    ms, d_all, d_settled, iters = [], [], [], []
    settle = int(round(5.0 / config.dt))
    for seed_road, x0 in zip(range(n_roads), suite_starts(n_roads, seed)):
        road = Road.random(seed_road)
        orig_act = ctrl.act

        def act(obs, _act=orig_act):
            u = _act(obs)
            iters.append(ctrl.last_status.iterations)
            return u

        ctrl.act = act
        traj = rollout(ctrl, road, x0, steps=int(round(steps * 0.1 / config.dt)), dt=config.dt, params=ctrl.params)
        ctrl.act = orig_act
        ms.append(traj.step_ms)
        d = np.abs(traj.x[:, 1])
        d_all.append(d)
        d_settled.append(d[settle:])
    ms_all = np.concatenate(ms)
    d_cat = np.concatenate(d_all)
    return {"name": f"{config.solver} N={config.N} dt={config.dt:.4g}", "build_s": build_s,
            "median_ms": float(np.median(ms_all)), "p95_ms": float(np.percentile(ms_all, 95)),
            "max_ms": float(ms_all.max()), "mean_iter": float(np.mean(iters)),
            "mean_d": float(d_cat.mean()), "settled_d": float(np.concatenate(d_settled).mean()),
            "max_d": float(d_cat.max()), "failures": ctrl.total_counters.failures,
            "steps": ctrl.total_counters.steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--roads", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps of 0.1 s per run (more at a finer dt)")
    parser.add_argument("--seed", type=int, default=1234)
    args = parser.parse_args()
    torch.set_num_threads(1)
    base = NMPCConfig()
    variants = [base, dataclasses.replace(base, solver="ipopt"),
                dataclasses.replace(base, dt=1 / 30, N=60)]
    rows = [run_suite(cfg, args.roads, args.steps, args.seed) for cfg in variants]
    head = (f"{'variant':36s} {'median ms':>9s} {'p95 ms':>7s} {'max ms':>7s} {'iter':>5s} "
            f"{'mean|d| m':>9s} {'t>=5s':>7s} {'max|d| m':>8s} {'fail':>9s}")
    print(f"NMPC expert, {args.roads} roads x {args.steps * 0.1:.0f} s from perturbed starts, 1 thread")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['name']:36s} {r['median_ms']:9.2f} {r['p95_ms']:7.2f} {r['max_ms']:7.2f} {r['mean_iter']:5.2f} "
              f"{r['mean_d']:9.4f} {r['settled_d']:7.4f} {r['max_d']:8.3f} {r['failures']:4d}/{r['steps']:<4d}")
    a = PAPER_ANCHOR
    print(f"{a['name']:36s} {a['median_ms']:9.1f} {'':>7s} {'':>7s} {'':>5s} {a['mean_d']:9.4f}")


if __name__ == "__main__":
    main()
