"""The perception stage's step: the windows' frames through the CNN with and without gradient.

    .venv/bin/python benchmarks/bench_perception.py [--steps 100] [--blocks 3]

Times :func:`attclf.training.perception.fit`'s own loop (sampling, forward, backward, clipping,
Adam; its record's ``train_s``) of the demo preset's stage (``demo_preset``: 16 single frames
and two 16-frame expert windows a step, 64 x 160 frames cropped to 44 x 160) on random frames,
once with ``window_encoder_grad=True`` (the windows' loss reaches the CNN) and once with
``False`` (their frames pass the CNN without gradient), on one and on two torch threads. The
two variants alternate in ``--blocks`` blocks of ``--steps`` steps each, and each cell is the
block median in ms a step; the ratio is the figure of merit (a shared machine's absolute times
drift, ratios measured side by side do not).
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace

import torch

from attclf.data.perception import FrameSet
from attclf.training import demo_preset as train_demo
from attclf.training.perception import demo_preset, fit


def frames(n: int, roads: int, height: int, width: int, seed: int) -> FrameSet:
    """``n`` random frames on ``roads`` roads (consecutive frames share a road, as a dataset
    stores an episode's frames), with random targets."""
    gen = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (n, 3, height, width), dtype=torch.uint8, generator=gen)
    state = torch.randn(n, 6, generator=gen) * torch.tensor([1.0, 0.5, 0.1, 1.0, 0.1, 0.01])
    return FrameSet(image, state, torch.ones(n, dtype=torch.bool), torch.arange(n) * roads // n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--blocks", type=int, default=3)
    args = ap.parse_args()
    policy = train_demo().policy
    bb = policy.backbone
    pf, ex = frames(2000, 40, bb.height, bb.width, 0), frames(2000, 20, bb.height, bb.width, 1)
    base = replace(demo_preset(policy, frames="synthetic", data="synthetic"), steps=args.steps)
    print(f"perception stage step, demo preset ({base.batch_size} frames + {base.windows} windows of "
          f"{base.seq_len} frames, {bb.height - bb.crop_top} x {bb.width} into the CNN), "
          f"median of {args.blocks} blocks of {args.steps} steps")
    print(f"{'threads':>7} {'windows through CNN, grad [ms/step]':>36} {'without grad [ms/step]':>23} {'speed-up':>9}")
    for threads in (1, 2):
        times: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(args.blocks):
            for grad in (True, False):
                cfg = replace(base, window_encoder_grad=grad, threads=threads)
                torch.set_num_threads(threads)
                _, record, _ = fit(cfg, pf, ex)
                times[grad].append(1e3 * record["train_s"] / args.steps)
        with_grad, without = statistics.median(times[True]), statistics.median(times[False])
        print(f"{threads:>7} {with_grad:>36.1f} {without:>23.1f} {with_grad / without:>8.2f}x")


if __name__ == "__main__":
    main()
