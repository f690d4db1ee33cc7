"""Grid search of the fixed CLF-QP parameters (k1, k2, c1, eps) for the CLF baseline.

Every combination drives the same cars (roads, initial offsets) in one batched rollout with
the state known; combinations are ranked by mean |d| (ties: max |d|). The chosen defaults
live in ``attclf.clf.CLFQPConfig``; this script is how they were chosen.

    .venv/bin/python scripts/tune_clf_qp.py --roads 8
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch

from attclf.clf import CLFQPConfig, clf_qp_problem, lane_keeping_clf
from attclf.control.clf_qp import speed_reference
from attclf.dynamics import V, VehicleParams
from attclf.evaluation.rollout import rollout_batch
from attclf.qp import solve_qp
from attclf.road import Road

GRID = {"k1": (0.3, 0.5, 0.8, 1.2), "k2": (0.1, 0.3, 0.6, 1.0), "c1": (0.3, 1.0, 3.0), "eps": (0.5, 1.0, 2.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--roads", type=int, default=8)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1000, help="first road seed (disjoint from the demo's 0..)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    params, base = VehicleParams(), CLFQPConfig()
    rng = np.random.default_rng(args.seed)
    x0_cars = np.stack([[0.0, rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3), 8.0, 0.0] for _ in range(args.roads)])
    combos = [dict(zip(GRID, vals)) for vals in itertools.product(*GRID.values())]
    roads = [Road.random(args.seed + i) for i in range(args.roads)] * len(combos)
    att = torch.tensor([[c["k1"], c["k2"], c["c1"], c["eps"]] for c in combos for _ in range(args.roads)],
                       dtype=torch.float64)
    x0 = torch.as_tensor(np.tile(x0_cars, (len(combos), 1)))

    def control(x, kappa):
        terms = lane_keeping_clf(x, kappa, att[:, 0], att[:, 1], att[:, 2], params)
        u_ref = speed_reference(x[:, V], base.v_target, base.k_v, params)
        Q, p, G, h = clf_qp_problem(terms, u_ref, att[:, 3], params, (base.H_a, base.H_omega), base.slack_weight)
        with torch.no_grad():
            return solve_qp(Q, p, G, h)[:, :2]

    xs, us = rollout_batch(control, roads, x0, args.steps, 0.1, params)
    d = xs[1:, :, 1].abs().reshape(args.steps, len(combos), args.roads)
    du = (us[1:, :, 1] - us[:-1, :, 1]).abs().mean(0).reshape(len(combos), args.roads)
    rows = sorted(((float(d[:, i].mean()), float(d[:, i].max()), float(du[i].mean()), combos[i])
                   for i in range(len(combos))), key=lambda r: (r[0], r[1]))
    print(f"{len(combos)} combinations x {args.roads} roads x {args.steps} steps")
    print(f"{'k1':>5} {'k2':>5} {'c1':>5} {'eps':>5} {'mean|d|':>8} {'max|d|':>7} {'mean|du_w|':>10}")
    for mean_d, max_d, du_w, c in rows[:15]:
        print(f"{c['k1']:>5} {c['k2']:>5} {c['c1']:>5} {c['eps']:>5} {mean_d:>8.4f} {max_d:>7.3f} {du_w:>10.4f}")
    current = {k: getattr(base, k) for k in GRID}
    rank = next((i for i, r in enumerate(rows) if r[3] == current), None)
    print(f"current defaults {current}: " + ("not on the grid" if rank is None else
          f"rank {rank + 1}, mean|d| {rows[rank][0]:.4f}, max|d| {rows[rank][1]:.3f}"))


if __name__ == "__main__":
    main()
