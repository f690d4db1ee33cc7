"""The lane-keeping reference of the obstacle suite's "mean |d| away from obstacles".

Drives each controller on the held-out episodes of ``attclf evaluate --scenario obstacles``
(same seeds: the same roads, scenes and starts) with no obstacle on the road, and averages
``|d|`` over the steps that the obstacles scenario counts as away from obstacles (more than
``attclf.evaluation.metrics.AWAY_M`` along the road from every obstacle that scenario draws on the
road; ``obstacle_metrics``). A controller that avoids the obstacles and then keeps its lane as
well as lane keeping alone has the same number there; on the obstacle suite itself the CLF-QP
hits most obstacles, which ends its episodes early and leaves its away steps mostly in the
first seconds of the start transient.

    .venv/bin/python scripts/obstacle_reference.py [--controller clf] [--episodes 20] [--steps 300] \
        [--per-episode]

``--per-episode`` also prints each episode's value and away steps (to compare with the episodes
of a results.json, e.g. only those whose car passed every obstacle).
"""

from __future__ import annotations

import argparse

import numpy as np


def reference(name: str, episodes: int, steps: int) -> list[tuple[int, float | None, int]]:
    """Per episode: its seed, its mean ``|d|`` [m] over its away steps (None: none) and their count."""
    from attclf.evaluation import SuiteConfig, parse_controllers
    from attclf.evaluation.episode import episode_options
    from attclf.evaluation.metrics import obstacle_metrics, step_deviation
    from attclf.sim import LaneKeepingEnv
    from attclf.sim.observation import access_of, gate, to_observation
    from attclf.sim.obstacles import draw_obstacles

    obstacles = SuiteConfig(episodes=episodes, steps=steps, scenario="obstacles")
    plain = SuiteConfig(episodes=episodes, steps=steps, scenario="normal")
    (spec,) = parse_controllers([name], dt=plain.dt)
    ctrl = spec()
    env = LaneKeepingEnv(plain.env_config(render=False), road_in_info=True)
    out = []
    for seed in plain.seeds:
        obs, info = env.reset(seed=seed, options=episode_options(seed))
        ctrl.reset()
        d_after, s_after, jumped = np.zeros(steps), np.zeros(steps), np.zeros(steps, dtype=bool)
        for k in range(steps):
            before = info["interventions"]
            obs, _, _, _, info = env.step(ctrl.act(gate(to_observation(obs, info), access_of(ctrl))))
            d_after[k], s_after[k], jumped[k] = info["x"][1], info["s"], info["interventions"] > before
        assert env.road is not None and obstacles.obstacles is not None
        truths = draw_obstacles(seed, env.road, obstacles.obstacles).truths  # the scenario's draw
        m = obstacle_metrics(step_deviation(d_after, jumped, env.config.road.width), s_after, truths,
                             np.zeros(steps), 0)
        out.append((seed, m["mean_abs_d_away"], m["steps_away"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", action="append", default=None, help="controller name (repeatable; default clf)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--per-episode", action="store_true", help="also print each episode's value")
    args = ap.parse_args()
    print(f"{'controller':<12} {'mean|d| away m':>14} {'away steps':>10}   (no obstacles on the road)")
    for name in args.controller or ["clf"]:
        rows = reference(name, args.episodes, args.steps)
        count = sum(n for _, _, n in rows)
        total = sum(v * n for _, v, n in rows if v is not None)
        print(f"{name:<12} {total / count:>14.4f} {count:>10d}")
        for seed, value, n in rows if args.per_episode else ():
            print(f"  seed {seed}: {'-' if value is None else f'{value:.4f}'} over {n} steps")


if __name__ == "__main__":
    main()
