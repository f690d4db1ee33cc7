"""Perception stages scored on many held-out roads, with intervals over roads and seeds.

A run's test split holds few roads (the demo data's 14, one of them without a lane line), and
the stage's error is mostly a per-road bias, so its RMSE over all test roads is a noisy number.
This scores perception stages on an expert dataset of its own (every episode, ``--split all``;
generate it with seeds no training data uses, e.g. ``attclf generate --preset demo --seed
300000 --episodes 300 --output DIR``) through the LSTM over non-overlapping 8-frame windows, as
``notes.md`` scores the test split, and prints per group of stages (one method, one network per
training seed) the RMSE of d, mu, kappa over all roads and by road marking (a lane line; edge lines) with 95 % intervals
over the roads and the group's seeds (:func:`attclf.report.perception_stats.rmse_interval`),
then each network's RMSE d with its interval over roads. ``--against NAME`` adds each other
group's RMSE d as a ratio to group NAME's, on the same roads
(:func:`attclf.report.perception_stats.rmse_ratio_interval`; below 1: finer than NAME). A group
given as ``NAME=PATH[,PATH...]@DATA2`` is scored on DATA2 instead: the same roads rendered
another way (the same seeds and episodes, another renderer), compared road by road.

usage: python scripts/perception_heldout.py DATA GROUP=PATH[,PATH...][@DATA2] [...] [--split all] [--seq-len 8]
       [--against NAME]
       (PATH: a perception.pt of ``attclf reproduce`` or of ``scripts/perception_variants.py --save``)
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from attclf.data.perception import FrameSet, load_frames
from attclf.policies.modular import load_perception_net
from attclf.report.perception_stats import rmse_interval, rmse_ratio_interval
from attclf.training.perception_scores import RoadErrors, road_errors

TARGETS = (("d", "m"), ("mu", "rad"), ("kappa", "1/m"))


def interval_text(errors: list[RoadErrors], target: str, digits: int = 3) -> str:
    roads = len(errors[0].road)
    if not roads:
        return "—"
    iv = rmse_interval(errors, target)
    return iv.text(digits) if roads > 1 else f"{iv.mean:.{digits}f} (1 road)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("groups", nargs="+", help="NAME=PATH[,PATH...][@DATA2]")
    ap.add_argument("--split", default="all")
    ap.add_argument("--seq-len", type=int, default=8)
    ap.add_argument("--against", default="", help="a group's NAME: the others' RMSE d as a ratio to its")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sets = {args.data: load_frames(args.data, args.split)}
    fs = sets[args.data]
    groups: dict[str, list[str]] = {}
    where: dict[str, FrameSet] = {}
    for spec in args.groups:
        name, sep, paths = spec.partition("=")
        if not sep or not paths:
            raise SystemExit(f"{spec!r}: expected NAME=PATH[,PATH...][@DATA2]")
        paths, _, data = paths.partition("@")
        groups[name] = paths.split(",")
        if data and data not in sets:
            sets[data] = load_frames(data, args.split)
        where[name] = sets[data or args.data]
    if args.against and args.against not in groups:
        raise SystemExit(f"--against {args.against!r}: no such group (groups: {', '.join(groups)})")
    errors = {name: [road_errors(load_perception_net(p), where[name], args.seq_len) for p in paths]
              for name, paths in groups.items()}
    first = next(iter(errors.values()))[0]
    marked, bare = int(first.lane_visible.sum()), int((~first.lane_visible).sum())
    print(f"{args.data} ({args.split}): {len(fs)} frames, {len(first.road)} roads ({marked} with a lane line, "
          f"{bare} without; {int(first.edge_line.sum())} with edge lines), through the LSTM over {args.seq_len}-frame windows; 95 % intervals over roads and seeds\n")
    head = (["stages", "seeds"] + [f"RMSE {t} [{u}]" for t, u in TARGETS]
            + ["d, lane line", "d, no line", "d, edge lines", "d, no edge line"])
    print("| " + " | ".join(head) + " |\n|---|---:|" + "---:|" * (len(head) - 2))
    for name, errs in errors.items():
        cells = [interval_text(errs, t, 4 if t == "kappa" else 3) for t, _ in TARGETS]
        cells += [interval_text([e.subset(e.lane_visible) for e in errs], "d"),
                  interval_text([e.subset(~e.lane_visible) for e in errs], "d"),
                  interval_text([e.subset(e.edge_line) for e in errs], "d"),
                  interval_text([e.subset(~e.edge_line) for e in errs], "d")]
        print(f"| {name} | {len(errs)} | " + " | ".join(cells) + " |")
    print("\n| network | RMSE d [m], interval over roads | d, lane line | d, no line | d, edge lines | d, no edge line |\n"
          "|---|---:|---:|---:|---:|---:|")
    for name, errs in errors.items():
        for path, e in zip(groups[name], errs):
            print(f"| {name}: {path} | {interval_text([e], 'd')} | {interval_text([e.subset(e.lane_visible)], 'd')} | "
                  f"{interval_text([e.subset(~e.lane_visible)], 'd')} | {interval_text([e.subset(e.edge_line)], 'd')} | "
                  f"{interval_text([e.subset(~e.edge_line)], 'd')} |")

    if args.against:
        ref = errors[args.against]
        kinds = (("all roads", lambda e: np.ones(len(e.road), dtype=bool)), ("edge lines", lambda e: e.edge_line),
                 ("no edge line", lambda e: ~e.edge_line))
        print(f"\n| RMSE d as a ratio to {args.against}'s, 95 % interval | " + " | ".join(k for k, _ in kinds)
              + " |\n|---|" + "---:|" * len(kinds))
        for name, errs in errors.items():
            if name != args.against:
                cells = [rmse_ratio_interval([e.subset(f(e)) for e in errs], [e.subset(f(e)) for e in ref]).text()
                         for _, f in kinds]
                print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
