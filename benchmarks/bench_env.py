"""Environment reset and step times: a new road per reset against a road pool, image and state.

A reset onto a road never seen builds the road (``Road.random``: draws until self-avoiding) and,
in image mode, its render field (``attclf.sim.field``, 0.5 m cells over the road's extent);
``road_pool=N`` builds each of N roads once, so later resets pay for the scene, the start and
the first frame only. The first table gives the median and the 90th percentile of resets in
each setting, side by side in one run; the second what a new road costs by part, with the
self-avoidance test as it was (all pairs, ``Road.self_clearance``) next to the one that
``Road.random`` uses (``Road.clears``, close pairs only; the same decisions); the third the
step times. Wall clock and process CPU time per call (CPU time is less sensitive to other load
on the machine). Torch runs one intra-op thread; 64x160 frames (the default camera).

    .venv/bin/python benchmarks/bench_env.py
    .venv/bin/python benchmarks/bench_env.py --sb3 state 16384   # SB3 PPO steps/s and returns
    .venv/bin/python benchmarks/bench_env.py --sb3 image 768

``--sb3 MODE STEPS`` instead trains SB3's PPO (defaults; ``CnnPolicy`` with ``n_steps=256``,
``batch_size=64`` for images) for STEPS steps with ``normalize_actions`` and a 64-road pool,
and prints steps/s and the episode returns at the start and the end.
"""

from __future__ import annotations

import sys
import time

import gymnasium as gym
import numpy as np
import torch

import attclf  # noqa: F401  (registers attclf/LaneKeeping-v0)
from attclf.road import Road, RoadConfig
from attclf.sim.env import LaneKeepingEnv
from attclf.sim.field import RoadField
from attclf.sim.scene import draw_scene


def timed(fn, repeat: int) -> np.ndarray:
    """Seconds of ``repeat`` calls of ``fn``, ``(2, repeat)``: wall clock, process CPU time."""
    out = np.empty((2, repeat))
    for k in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        out[:, k] = time.perf_counter() - t, time.process_time() - c
    return out


def reset_times(obs_mode: str, pool: int, repeat: int) -> np.ndarray:
    env = LaneKeepingEnv(obs_mode=obs_mode, road_pool=pool)
    env.reset(seed=0)  # builds the renderer
    for seed in range(pool):  # every pool road once: what a long run amortises
        env.reset(options={"road_seed": seed})
    return timed(env.reset, repeat)


def step_times(obs_mode: str, repeat: int) -> np.ndarray:
    env = LaneKeepingEnv(obs_mode=obs_mode, road_pool=1, max_steps=10**6, intervention=True)
    env.reset(seed=0)
    return timed(lambda: env.step(np.zeros(2)), repeat)


def ms(t: np.ndarray) -> str:
    """Median and 90th percentile [ms], wall clock then CPU."""
    return " ".join(f"{1e3 * np.median(x):>9.1f} {1e3 * np.quantile(x, 0.9):>9.1f}" for x in t)


HEAD = f"{'median ms':>9} {'p90 ms':>9} {'cpu med':>9} {'cpu p90':>9}"


def sb3(mode: str, steps: int) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("attclf/LaneKeeping-v0", obs_mode=mode, config={"normalize_actions": True, "road_pool": 64}))
    extra = {} if mode == "state" else {"n_steps": 256, "batch_size": 64}
    model = PPO("MlpPolicy" if mode == "state" else "CnnPolicy", env, seed=0, verbose=0, device="cpu", **extra)
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall, done = time.perf_counter() - t, model.num_timesteps  # whole rollouts: at least `steps`
    r = np.asarray(env.get_episode_rewards())
    print(f"PPO {mode}: {done} steps in {wall:.0f} s = {done / wall:.1f} steps/s, {r.size} episodes; return "
          f"mean of the first 20 {r[:20].mean():.1f}, of the last 20 {r[-20:].mean():.1f}, best {r.max():.1f}")


def main() -> None:
    torch.set_num_threads(1)
    if sys.argv[1:2] == ["--sb3"]:
        sb3(sys.argv[2], int(sys.argv[3]))
        return
    print(f"{'reset':<28} {'n':>4} {HEAD}")
    for mode in ("image", "state"):
        for pool, repeat in ((0, 15 if mode == "image" else 40), (16, 60)):
            label = f"{mode}, " + ("new road each reset" if pool == 0 else f"road_pool={pool}")
            print(f"{label:<28} {repeat:>4} {ms(reset_times(mode, pool, repeat))}", flush=True)

    config = RoadConfig()
    roads = [Road.random(k) for k in range(10)]
    seeds = iter(range(1000, 10**6))
    print(f"\n{'a new road, by part':<44} {HEAD}")
    parts = (
        ("Road.random (draws until self-avoiding)", lambda: Road.random(next(seeds), config), 15),
        ("one draw's self-avoidance: self_clearance", lambda: roads[0].self_clearance() >= config.min_clearance, 15),
        ("one draw's self-avoidance: clears", lambda: roads[0].clears(config.min_clearance), 15),
        ("render field (image mode)", lambda: RoadField(roads[1]), 5),
        ("draw_scene", lambda: draw_scene(next(seeds), roads[2]), 30),
    )
    for label, fn, repeat in parts:
        print(f"{label:<44} {ms(timed(fn, repeat))}", flush=True)

    print(f"\n{'step':<28} {'n':>4} {HEAD}")
    for mode in ("image", "state"):
        print(f"{mode:<28} {200:>4} {ms(step_times(mode, 200))}", flush=True)


if __name__ == "__main__":
    main()
