"""Episodes per CPU-second: the per-episode runner against lockstep evaluation, side by side.

Runs the same held-out suite (``--episodes`` x ``--steps``, normal scenario) through
:func:`attclf.evaluation.evaluate` twice per image policy, ``runner="episode"`` and
``runner="lockstep"`` (``--batch`` episodes per chunk), in this process (one torch thread,
``workers=1``), and prints episodes per CPU-second (``time.process_time``, so other load on
the machine matters less) with their ratio. Policies at initial weights (paper-size
CNN+LSTM), which cost about what trained ones do per step. Each road's render field is built
once before the timings (both runners share the road cache; a fresh process builds it on the
first frame of a road, the same cost for either runner): the columns ``field s/road`` and
``ratio cold`` add that cost back, once per episode.

    .venv/bin/python benchmarks/bench_eval.py [--episodes 64] [--steps 60] [--batch 64]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from attclf.policies.policies import PolicyKind

METHODS: dict[str, PolicyKind] = {"att-clf-image": "att_clf_image", "v-e2e": "v_e2e"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=64, help="episodes of the suite (default 64)")
    ap.add_argument("--steps", type=int, default=60, help="steps per episode (default 60)")
    ap.add_argument("--batch", type=int, default=64, help="episodes per lockstep chunk (default 64)")
    args = ap.parse_args()

    import torch

    from attclf.evaluation import EvaluateConfig, SuiteConfig, evaluate, parse_controllers
    from attclf.experiments.threads import torch_threads
    from attclf.policies import PolicyConfig, build_policy
    from attclf.policies.checkpoint import save_checkpoint
    from attclf.sim.core import cached_road
    from attclf.sim.field import road_field
    from attclf.sim.render import Renderer

    suite = SuiteConfig(episodes=args.episodes, steps=args.steps)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, torch_threads(1):
        env = suite.env_config(render=True)
        cell = Renderer(env.camera).field_cell
        t0 = time.process_time()
        for seed in suite.seeds:  # the render field of every road, built once, outside the timings
            road_field(cached_road(seed, env.road), cell)
        field_s = (time.process_time() - t0) / len(suite.seeds)
        for name, kind in METHODS.items():
            torch.manual_seed(0)
            path = str(Path(tmp) / f"{kind}.pt")
            save_checkpoint(path, build_policy(PolicyConfig(kind=kind)))
            specs = parse_controllers([name], [f"{name}={path}"])
            rate = {}
            for runner in ("episode", "lockstep"):
                cfg = EvaluateConfig(output="", workers=1, progress=False, runner=runner, batch=args.batch)
                evaluate(specs, SuiteConfig(episodes=min(2, args.episodes), steps=2), cfg)  # imports, first calls
                t = time.process_time()
                out = evaluate(specs, suite, cfg)
                cpu = time.process_time() - t
                rate[runner] = (suite.episodes / cpu, cpu, out["controllers"][name]["mean_deviation_m"])
            cold = [suite.episodes / (rate[r][1] + field_s * suite.episodes) for r in ("episode", "lockstep")]
            rows.append((name, rate["episode"], rate["lockstep"], cold[1] / cold[0]))
    head = (f"{'policy':<15} {'episode ep/CPU-s':>16} {'lockstep ep/CPU-s':>17} {'ratio':>6} {'ratio cold':>10} "
            f"{'mean|d| episode':>15} {'mean|d| lockstep':>16}")
    print(f"suite: {suite.episodes} episodes x {suite.steps} steps, lockstep batch {args.batch}, one torch thread; "
          f"field s/road {field_s:.3f}")
    print(head)
    print("-" * len(head))
    for name, ep, lk, cold in rows:
        print(f"{name:<15} {ep[0]:>16.3f} {lk[0]:>17.3f} {lk[0] / ep[0]:>5.1f}x {cold:>9.1f}x {ep[2]:>15.4f} "
              f"{lk[2]:>16.4f}")


if __name__ == "__main__":
    main()
