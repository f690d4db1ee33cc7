"""Sizing the ``study`` preset of ``attclf reproduce`` from measured evaluation rates.

Measures the CPU time of one held-out episode of ``--steps`` steps per method in this process
(after one warm-up episode; one torch thread; learned policies at initial weights, which cost
about the same per step as trained ones; CPU time, so other load on the machine matters less),
then projects the study's evaluation time (100 episodes; seeds x learned methods; normal and
sun glare) on ``--workers`` processes, and adds the training time per policy given with
``--train-s`` (seconds per policy at the demo preset, measured in a demo run's stages.json;
``reproduce`` trains ``--workers`` policies side by side, so use a time measured that way).
Prints a table of seconds per episode and each method's share of the evaluation.

    .venv/bin/python benchmarks/bench_study.py [--steps 300] [--workers 2] [--train-s 150]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="steps of the measured episode (default 300)")
    ap.add_argument("--workers", type=int, default=2, help="evaluation processes to project for (default 2)")
    ap.add_argument("--train-s", type=float, default=150.0,
                    help="training seconds per policy, trained beside another (default 150)")
    ap.add_argument("--data-s", type=float, default=50.0, help="data generation seconds (default 50)")
    args = ap.parse_args()

    import torch

    from attclf.evaluation import (
        ControllerSpec,
        SuiteConfig,
        build_controller,
        make_env,
        run_episode,
    )
    from attclf.experiments.config import GLARE_METHODS, KINDS, NORMAL_METHODS, ReproduceConfig
    from attclf.experiments.plan import controller_specs
    from attclf.experiments.threads import torch_threads
    from attclf.methods import policy_kind
    from attclf.policies import PolicyConfig, build_policy
    from attclf.policies.checkpoint import save_checkpoint

    cfg = ReproduceConfig(preset="study")
    with tempfile.TemporaryDirectory() as tmp, torch_threads(1):
        torch.manual_seed(0)
        ckpt = {}
        for kind in KINDS:
            ckpt[kind] = str(Path(tmp) / f"{kind}.pt")
            save_checkpoint(ckpt[kind], build_policy(PolicyConfig(kind=kind)))
        per_episode: dict[tuple[str, str], float] = {}
        for scenario, methods in (("normal", NORMAL_METHODS), ("sun-glare", GLARE_METHODS)):
            suite = SuiteConfig(episodes=1, steps=args.steps, scenario=scenario)
            for name in methods:
                base = name.split("+")[0]
                spec = ControllerSpec(name=name, base=base, checkpoint=ckpt.get(policy_kind(base) or ""),
                                      uncertainty_samples=cfg.uncertainty_samples if "+up" in name else None)
                env = make_env(suite, render=spec.observation == "image")
                controller = build_controller(spec)
                run_episode(controller, env, suite.seed + 1)  # compiles and caches outside the timing
                t0 = time.process_time()
                run_episode(controller, env, suite.seed)
                per_episode[(scenario, name)] = (time.process_time() - t0) * 300 / args.steps
    counts = {s: {sp.name.split("@")[0]: 0 for sp in controller_specs(cfg, m)}
              for s, m in (("normal", NORMAL_METHODS), ("sun-glare", GLARE_METHODS))}
    for s, m in (("normal", NORMAL_METHODS), ("sun-glare", GLARE_METHODS)):
        for sp in controller_specs(cfg, m):
            counts[s][sp.name.split("@")[0]] += 1
    total_eval = sum(per_episode[(s, n)] * k * cfg.suite_episodes for s in counts for n, k in counts[s].items())
    print(f"bench_study: CPU s per 300 steps, from one {args.steps}-step episode per method, 1 thread; study = {cfg.n_seeds} seeds x "
          f"{cfg.suite_episodes} episodes")
    print(f"{'scenario':<10} {'method':<18} {'s/episode':>10} {'controllers':>12} {'share of eval':>14}")
    for (s, n), sec in per_episode.items():
        k = counts[s][n]
        print(f"{s:<10} {n:<18} {sec:>10.2f} {k:>12} {sec * k * cfg.suite_episodes / total_eval:>13.1%}")
    train = args.train_s * len(KINDS) * cfg.n_seeds / args.workers
    eval_wall = total_eval / args.workers
    print(f"projected: data {args.data_s / 60:.0f} min + training {train / 60:.0f} min ({len(KINDS)} policies x "
          f"{cfg.n_seeds} seeds x {args.train_s:.0f} s, {args.workers} side by side) + evaluation {eval_wall / 60:.0f} min "
          f"({total_eval / 60:.0f} CPU-min on {args.workers} workers) = {(args.data_s + train + eval_wall) / 3600:.2f} h")


if __name__ == "__main__":
    main()
