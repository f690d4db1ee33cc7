"""Throughput of guided dataset generation, NMPC expert inside: frames/s per backend and worker count.

A small run of the demo settings (64 x 160 images, episodes of ``--steps`` frames) per
(backend, worker count) into a temporary folder; time includes worker start-up (imports, one
NMPC build each; for Ray also starting a local Ray instance) and writing the compressed HDF5
chunks, as in a real ``attclf generate``. Prints a table with each row's rate relative to the
first row's, measured in the same run.

    .venv/bin/python benchmarks/bench_generate.py [--episodes 12] [--steps 50] [--backends local ray]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from pathlib import Path

from attclf.data import demo_preset, generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=12, help="episodes per run (default 12)")
    ap.add_argument("--steps", type=int, default=50, help="frames per episode (default 50)")
    ap.add_argument("--episodes-per-chunk", type=int, default=2, help="episodes per chunk (default 2)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    ap.add_argument("--backends", nargs="+", default=["local"], choices=["local", "ray"],
                    help="backends (default local)")
    args = ap.parse_args()
    rows = []
    for backend in args.backends:
        for workers in args.workers:
            with tempfile.TemporaryDirectory() as tmp:
                cfg = dataclasses.replace(demo_preset(), output=str(Path(tmp) / "d"), episodes=args.episodes,
                                          steps=args.steps, episodes_per_chunk=args.episodes_per_chunk,
                                          workers=workers, progress=False, backend=backend)
                s = generate(cfg)
                size = sum(p.stat().st_size for p in Path(cfg.output).glob("chunk-*.h5"))
            # Per-worker rollout rate: frames over the time spent inside chunks (no start-up).
            chunk_rate = s.frames / sum(r.elapsed_s for r in s.new)
            rows.append((backend, workers, s.frames, s.elapsed_s, s.frames_per_s, chunk_rate, s.failures,
                         size / max(s.frames, 1) / 1024))
    print(f"bench_generate: {args.episodes} episodes x {args.steps} steps, "
          f"{demo_preset().height}x{demo_preset().width} images, {args.episodes_per_chunk} episodes/chunk, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"{'backend':>7} | {'workers':>7} | {'frames':>6} | {'time [s]':>8} | {'frames/s':>8} | {'x row 1':>7} | "
          f"{'per worker, in chunks':>21} | {'failures':>8} | {'KiB/frame':>9}")
    print("-" * 108)
    first = rows[0][4]
    for b, w, n, t, fps, rate, fail, kib in rows:
        print(f"{b:>7} | {w:>7} | {n:>6} | {t:>8.1f} | {fps:>8.1f} | {fps / first:>7.2f} | {rate:>21.1f} | "
              f"{fail:>8} | {kib:>9.1f}")
    print("frames/s: wall clock of the whole call (start-up included); per worker, in chunks: frames over the "
          "summed chunk times")


if __name__ == "__main__":
    main()
