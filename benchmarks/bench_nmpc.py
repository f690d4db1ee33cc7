"""NMPC expert: step time and closed-loop lane-keeping accuracy, per solver variant.

Suite: ``--roads`` random roads (``Road.random(seed)``, seeds 0..), one 300-step run each from
a perturbed start (d0 ~ U(-1.5, 1.5) m, mu0 ~ U(-0.3, 0.3) rad, v0 = 8 m/s, delta0 = 0; the
starts are drawn from ``--seed``), plant ``attclf.dynamics.plant_step`` at dt = 0.1 s.
Mean |d| is over all states of all runs; "t>=5s" is the mean over t >= 5 s, after the
recovery from the start offset. Steering-rate label smoothness: ``|du_w|`` the mean change of
u_omega between steps [rad/s], ``jump`` the largest change per run (mean over runs), ``sat%``
the share of steps with |u_omega| at its bound. One thread, as a control step runs in
deployment.

    .venv/bin/python benchmarks/bench_nmpc.py [--roads 8] [--steps 300] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from attclf.control.nmpc import NMPCConfig, NMPCController
from attclf.evaluation.rollout import rollout
from attclf.road import Road

PAPER_ANCHOR = {"name": "paper NMPC (2080Ti + Ryzen, VISTA)", "median_ms": 818.0, "mean_d": 0.011}
# Offline optimum over the same 8 roads and starts (free speed): no controller's mean |d| is lower.
LOWER_BOUND_D = 0.0145
# The defaults before the weights were tuned, and the most accurate weights measured.
PREVIOUS_DEFAULT = NMPCConfig(w_d=100.0, wN_d=100.0, w_du_omega=0.01, tol=1e-6)
MAX_ACCURACY = NMPCConfig(w_d=30000.0, wN_d=30000.0, w_du_omega=0.01)


def suite_starts(n: int, seed: int) -> list[np.ndarray]:
    """``n`` perturbed starts ``(5,)`` on the lead-in of each road."""
    rng = np.random.default_rng(seed)
    return [np.array([0.0, rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3), 8.0, 0.0]) for _ in range(n)]


def run_suite(variants: dict[str, NMPCConfig], n_roads: int, steps: int, seed: int) -> list[dict]:
    """Closed-loop runs of each configuration; returns one table row per variant.

    The variants take turns road by road, so load from other jobs on the machine falls on
    all of them alike. Wall time is ``perf_counter`` around ``act``; CPU time is
    ``thread_time`` around the same call (what the step costs on one core, load or not).
    """
    ctrls = {}
    for name, config in variants.items():
        t0 = time.perf_counter()
        ctrls[name] = (NMPCController(config), time.perf_counter() - t0)
    acc = {name: {"wall": [], "cpu": [], "iters": [], "d": [], "settled": [], "du": [], "jump": [], "sat": []}
           for name in variants}
    for seed_road, x0 in zip(range(n_roads), suite_starts(n_roads, seed)):
        road = Road.random(seed_road)
        for name, (ctrl, _) in ctrls.items():
            config, r = ctrl.config, acc[name]
            orig_act = ctrl.act

            def act(obs, _act=orig_act, _ctrl=ctrl, _r=r):
                t0 = time.thread_time()
                u = _act(obs)
                _r["cpu"].append((time.thread_time() - t0) * 1e3)
                _r["iters"].append(_ctrl.last_status.iterations)
                return u

            ctrl.act = act
            try:
                traj = rollout(ctrl, road, x0, steps=int(round(steps * 0.1 / config.dt)), dt=config.dt,
                               params=ctrl.params)
            finally:
                ctrl.act = orig_act
            d = np.abs(traj.x[:, 1])
            du = np.abs(np.diff(traj.u[:, 1]))
            r["wall"].append(traj.step_ms)
            r["d"].append(d)
            r["settled"].append(d[int(round(5.0 / config.dt)):])
            r["du"].append(du)
            r["jump"].append(du.max())
            r["sat"].append(np.abs(traj.u[:, 1]) >= 0.99 * ctrl.params.u_omega_max)
    rows = []
    for name, (ctrl, build_s) in ctrls.items():
        r = acc[name]
        wall, cpu, d_cat = np.concatenate(r["wall"]), np.asarray(r["cpu"]), np.concatenate(r["d"])
        rows.append({"name": name, "build_s": build_s,
                     "median_ms": float(np.median(wall)), "p95_ms": float(np.percentile(wall, 95)),
                     "cpu_median_ms": float(np.median(cpu)), "cpu_p95_ms": float(np.percentile(cpu, 95)),
                     "mean_iter": float(np.mean(r["iters"])),
                     "mean_d": float(d_cat.mean()), "settled_d": float(np.concatenate(r["settled"]).mean()),
                     "max_d": float(d_cat.max()), "du_omega": float(np.concatenate(r["du"]).mean()),
                     "jump": float(np.mean(r["jump"])), "sat": float(np.concatenate(r["sat"]).mean()),
                     "failures": ctrl.total_counters.failures, "steps": ctrl.total_counters.steps})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--roads", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps of 0.1 s per run (more at a finer dt)")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--quick", action="store_true", help="only the default and the previous default")
    args = parser.parse_args()
    torch.set_num_threads(1)
    base = NMPCConfig()
    variants = {"sqp-qrqp N=20 (default)": base, "previous default": PREVIOUS_DEFAULT}
    if not args.quick:
        variants.update({"max accuracy (w_d 3e4, w_du_w 0.01)": MAX_ACCURACY,
                         "ipopt": dataclasses.replace(base, solver="ipopt"),
                         "sqp-qrqp N=60 dt=1/30": dataclasses.replace(base, dt=1 / 30, N=60)})
    rows = run_suite(variants, args.roads, args.steps, args.seed)
    head = (f"{'variant':36s} {'wall med':>8s} {'p95':>6s} {'cpu med':>7s} {'p95':>6s} {'iter':>5s} "
            f"{'mean|d|':>8s} {'t>=5s':>7s} {'max|d|':>6s} {'|du_w|':>6s} {'jump':>5s} {'sat%':>5s} {'fail':>9s}")
    print(f"NMPC expert, {args.roads} roads x {args.steps * 0.1:.0f} s from perturbed starts, 1 thread; "
          "step times in ms")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['name']:36s} {r['median_ms']:8.2f} {r['p95_ms']:6.2f} {r['cpu_median_ms']:7.2f} {r['cpu_p95_ms']:6.2f} "
              f"{r['mean_iter']:5.2f} {r['mean_d']:8.4f} {r['settled_d']:7.4f} {r['max_d']:6.3f} {r['du_omega']:6.3f} "
              f"{r['jump']:5.2f} {100 * r['sat']:5.1f} {r['failures']:4d}/{r['steps']:<4d}")
    a = PAPER_ANCHOR
    print(f"{a['name']:36s} {a['median_ms']:8.1f} {'':>6s} {'':>7s} {'':>6s} {'':>5s} {a['mean_d']:8.4f}")
    print(f"{'lower bound, any controller':36s} {'':>8s} {'':>6s} {'':>7s} {'':>6s} {'':>5s} {LOWER_BOUND_D:8.4f}"
          "   (scripts/nmpc_lower_bound.py, default suite)")


if __name__ == "__main__":
    main()
