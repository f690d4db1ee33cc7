"""The classical CLF-QP on the held-out suite: the cost weight H_a on u_a, and the gains at
the corners of the attention band of the learned att-CLFs.

Prints one row per variant: mean |d| [m] over the suite's episodes (the metric of
``attclf evaluate``), interventions per episode, and the mean |u_a| [m/s^2] the QP commands
(how much the CLF row is met by braking and accelerating instead of steering).

    python scripts/clf_qp_weights.py [--episodes 10] [--ratio 3.0]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import numpy as np
import torch

from attclf.clf import CLFQPConfig
from attclf.control.clf_qp import CLFQPController
from attclf.evaluation.runner import make_env, run_episode
from attclf.evaluation.suite import SuiteConfig


def measure(config: CLFQPConfig, suite: SuiteConfig, env) -> tuple[float, float, float]:
    ctrl = CLFQPController(config)
    eps = [run_episode(ctrl, env, seed, record=True) for seed in suite.seeds]
    mean_d = float(np.mean([np.mean(e["abs_d"]) for e in eps]))
    interventions = float(np.mean([e["interventions"] for e in eps]))
    u_a = float(np.mean([np.mean(np.abs(e["trajectory"]["u_a"])) for e in eps]))
    return mean_d, interventions, u_a


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--ratio", type=float, default=3.0, help="band ratio r: gains in [k_nom / r, k_nom * r]")
    args = ap.parse_args()
    torch.set_num_threads(1)
    suite = SuiteConfig(episodes=args.episodes)
    env = make_env(suite, render=False)
    base = CLFQPConfig()
    rows = [("H_a = 1", dataclasses.replace(base, H_a=1.0)), ("H_a = 49", dataclasses.replace(base, H_a=49.0))]
    r = args.ratio
    for signs in itertools.product((-1, 1), repeat=3):
        gains = {n: getattr(base, n) * r ** s for n, s in zip(("k1", "k2", "c1"), signs)}
        label = "H_a = 49, " + ", ".join(f"{n} x{r:g}^{s:+d}" for n, s in zip(gains, signs))
        rows.append((label, dataclasses.replace(base, H_a=49.0, **gains)))
    print(f"suite {suite.name}: {suite.episodes} episodes x {suite.steps} steps, seeds {suite.seed}..")
    print(f"{'variant':44s} {'mean|d| m':>10s} {'interv/ep':>10s} {'mean|u_a|':>10s}")
    for label, cfg in rows:
        d, n, ua = measure(cfg, suite, env)
        print(f"{label:44s} {d:10.4f} {n:10.2f} {ua:10.3f}")


if __name__ == "__main__":
    main()
