"""Renderer throughput: frames/s at 64x160 and 128x320, batch 1 and 64, serial and a 2-thread pool.

Each cell renders random roads, scenes and poses (8 distinct roads per batch, as in data
generation) and reports the best of several timed calls after a warm-up (wall clock: other
load on the machine lowers it) and frames per second of process CPU time over all timed calls
(less sensitive to other load; with two threads it counts both). Torch runs one intra-op
thread; the pool renders whole chunks of 16 poses in parallel (``Renderer(threads=2)``). The
last column is the pool's wall-clock speed-up over the serial renderer, measured side by side.

    .venv/bin/python benchmarks/bench_render.py
"""

from __future__ import annotations

import time

import numpy as np
import torch

from attclf.road import Road
from attclf.sim.camera import CameraConfig
from attclf.sim.render import Renderer
from attclf.sim.scene import draw_scene


def bench(size: tuple[int, int], batch: int, threads: int, roads, scenes, seconds: float = 1.5) -> tuple[float, float]:
    """``(best wall-clock frames/s, frames per CPU second)`` of one table cell."""
    rend = Renderer(CameraConfig(height=size[0], width=size[1]), threads=threads)
    rng = np.random.default_rng(0)
    rr = [roads[k % len(roads)] for k in range(batch)]
    ss = [scenes[k % len(scenes)] for k in range(batch)]
    s = torch.tensor(rng.uniform(10, 300, batch))
    d = torch.tensor(rng.uniform(-1.5, 1.5, batch))
    mu = torch.tensor(rng.uniform(-0.3, 0.3, batch))
    rend.render(rr, ss, s, d, mu)  # warm-up: builds the road fields
    best, spent, calls, cpu0 = float("inf"), 0.0, 0, time.process_time()
    while spent < seconds or best == float("inf"):
        t = time.perf_counter()
        rend.render(rr, ss, s, d, mu)
        dt = time.perf_counter() - t
        best, spent, calls = min(best, dt), spent + dt, calls + 1
    return batch / best, batch * calls / (time.process_time() - cpu0)


def main() -> None:
    torch.set_num_threads(1)
    roads = [Road.random(k) for k in range(8)]
    scenes = [draw_scene(k, roads[k]) for k in range(8)]
    print(f"{'image':>8} {'batch':>6} {'serial f/s':>11} {'f/cpu-s':>8} {'pool(2) f/s':>12} {'f/cpu-s':>8} {'pool/serial':>12}")
    for size in ((64, 160), (128, 320)):
        for batch in (1, 64):
            one, one_cpu = bench(size, batch, 1, roads, scenes)
            two, two_cpu = bench(size, batch, 2, roads, scenes)
            print(f"{size[0]}x{size[1]:<4} {batch:>6} {one:>11.0f} {one_cpu:>8.0f} {two:>12.0f} {two_cpu:>8.0f} "
                  f"{two / one:>12.2f}", flush=True)


if __name__ == "__main__":
    main()
