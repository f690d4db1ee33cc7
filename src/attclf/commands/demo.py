"""``attclf demo``: the classical CLF-QP lane keeper, closed loop on state, on random roads.

Prints mean and max |d| per road and the per-step controller time, and writes
``<output>/clf_qp_demo.png`` (d(t), mu(t), u(t) and the roads with the driven paths) and
``<output>/clf_qp_demo.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from attclf.commands._output import writable_dir
from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.experiments.clf_demo import DemoConfig, run_demo


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="attclf demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(parser, DemoConfig)
    cfg = dataclass_from_args(parser.parse_args(argv), DemoConfig)
    writable_dir(cfg.output)
    s = run_demo(cfg)
    print(f"CLF-QP lane keeping, {cfg.roads} random roads x {cfg.steps} steps at dt = {cfg.dt} s (state known)")
    print(f"{'road':>5} {'d0 [m]':>8} {'mu0 [rad]':>10} {'steps':>6} {'mean|d| [m]':>12} {'max|d| [m]':>11} "
          f"{'ms/step':>8}")
    for r in s["roads"]:
        print(f"{r['road_seed']:>5} {r['d0']:>8.3f} {r['mu0']:>10.3f} {r['steps']:>6} {r['mean_abs_d']:>12.4f} "
              f"{r['max_abs_d']:>11.4f} {r['step_ms_median']:>8.3f}")
    print(f"all: mean |d| = {s['mean_abs_d']:.4f} m, max |d| = {s['max_abs_d']:.4f} m, controller "
          f"{s['step_ms_median']:.3f} ms/step median, {s['step_ms_p95']:.3f} ms p95")
    print(f"wrote {Path(cfg.output) / 'clf_qp_demo.png'} and {Path(cfg.output) / 'clf_qp_demo.json'}")
    return 0
