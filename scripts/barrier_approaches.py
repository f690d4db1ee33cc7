"""The CBF-CLF-QP's class-K gains on the sampled approaches of tests/clf/test_barrier.py.

32 cars at 5-10 m/s start 25-35 m behind an obstacle (half-size 2.2 x 0.9 m) whose centre is
within 1.2 m of the lane centre, on a straight road, and drive 5 s at dt = 0.01 s under the
batched torch controller. Per gain pair: the closest approach ``b`` (min / median over the
cars), the approaches with at least one barrier-infeasible frame, and the median final speed.

    .venv/bin/python scripts/barrier_approaches.py [--road-aligned] [--gains 1,2 --gains 2,4 ...]

Without ``--road-aligned`` the footprint is ``CBFConfig()``'s; with it, the boxy ``Footprint()``.
"""

from __future__ import annotations

import argparse

import torch

from attclf.clf.barrier import inflate, obstacle_barrier
from attclf.clf.footprint import Footprint
from attclf.control.cbf_clf_qp import CBFCLFQPController, CBFConfig
from attclf.dynamics import VehicleParams, plant_step

F64 = torch.float64


def approaches(footprint: Footprint, p1: float, p2: float, n: int = 32, steps: int = 500) -> dict:
    g = torch.Generator().manual_seed(4)
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)  # noqa: E731
    zeros = torch.zeros(n, dtype=F64)
    x = torch.stack((zeros, r(-0.5, 0.5), r(-0.05, 0.05), r(5, 10), zeros), dim=-1)
    obstacles = torch.stack((r(25, 35), r(-1.2, 1.2), torch.full((n,), 2.2, dtype=F64),
                             torch.full((n,), 0.9, dtype=F64)), dim=-1).unsqueeze(1)
    ctrl = CBFCLFQPController(cbf=CBFConfig(p1=p1, p2=p2, footprint=footprint))
    inflated, shape = inflate(obstacles, footprint), footprint.shape
    closest, flagged = obstacle_barrier(x, inflated, shape)[:, 0], torch.zeros(n, dtype=torch.bool)
    for _ in range(steps):
        u, infeasible = ctrl.control(x, zeros, obstacles)
        x = plant_step(x, u, 0.01, lambda s: zeros, VehicleParams())
        closest = torch.minimum(closest, obstacle_barrier(x, inflated, shape)[:, 0])
        flagged |= infeasible
    return {"min": float(closest.min()), "median": float(closest.median()), "infeasible": int(flagged.sum()),
            "v": float(x[:, 3].median())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--road-aligned", action="store_true", help="the boxy Footprint() instead of CBFConfig()'s")
    ap.add_argument("--gains", action="append", default=None, help="p1,p2 (repeatable)")
    args = ap.parse_args()
    footprint = Footprint() if args.road_aligned else CBFConfig().footprint
    print(f"{'(p1, p2)':<10} {'closest b min':>13} {'median':>7} {'infeasible':>10} {'final v':>7}")
    for gains in args.gains or ["1,2", "2,4"]:
        p1, p2 = (float(v) for v in gains.split(","))
        m = approaches(footprint, p1, p2)
        print(f"({p1:g}, {p2:g}){'':<4} {m['min']:>13.3f} {m['median']:>7.3f} {m['infeasible']:>10d} {m['v']:>7.2f}")


if __name__ == "__main__":
    main()
