"""Which roads a perception stage reads to one side: its per-road bias in d by what the road shows.

Runs each network through the LSTM over non-overlapping 8-frame windows of every road of a
dataset (:func:`attclf.training.perception_scores.road_errors`, as ``scripts/perception_heldout.py``
scores them) and splits each road's error in d into its bias (the road's mean error) and the
residual around it. Prints, per group of roads (edge
lines or not; without them, by centre line and by whether the shoulder's colour stands out from
the asphalt's, :func:`attclf.data.perception.lane_visibility`), the mean bias with its 95 %
interval over roads and networks (:func:`attclf.report.stats.mean_interval`; positive: the
estimate lies to the left of the car's true offset), the RMS of the roads' biases, the residual
and the RMSE. A bias shared by a whole group points at something the scene shows that group
the same way (on roads without edge lines the asphalt runs 0.25 m past the lane's edge).

usage: python scripts/perception_bias.py DATA PATH[,PATH...] [--split all]
       (PATH: a perception.pt of ``attclf reproduce`` or of ``scripts/perception_variants.py --save``)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from attclf.data.perception import load_frames, scene_lane
from attclf.data.schema import chunk_name, episode_table, open_chunk, read_manifest
from attclf.policies.modular import load_perception_net
from attclf.report.stats import Arm, mean_interval
from attclf.training.perception_scores import road_errors


def road_marks(folder: str) -> dict[int, dict[str, bool]]:
    """:func:`attclf.data.perception.lane_visibility` of every episode's scene, by episode id."""
    marks: dict[int, dict[str, bool]] = {}
    for c in range(int(read_manifest(Path(folder))["n_chunks"])):
        with open_chunk(Path(folder) / chunk_name(c)) as f:
            table = episode_table(f)
            for eid, scene in zip(table["id"], table["scene"]):
                marks[int(eid)] = scene_lane(scene)
    return marks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("paths")
    ap.add_argument("--split", default="all")
    args = ap.parse_args()
    torch.set_num_threads(1)
    fs = load_frames(args.data, args.split)
    marks = road_marks(args.data)
    errors = [road_errors(load_perception_net(path), fs, 8) for path in args.paths.split(",")]
    ids = errors[0].road
    B, M = np.stack([e.bias[:, 0] for e in errors]), np.stack([e.mse[:, 0] for e in errors])
    R = M - B**2  # the variance of a road's frames around its bias
    edge, centre, contrast = (np.array([marks[int(r)][k] for r in ids]) for k in ("edge_line", "center_line",
                                                                                   "shoulder_contrast"))
    groups = {"edge lines": edge, "no edge lines": ~edge,
              "no edge lines, centre line": ~edge & centre, "no edge lines, no centre line": ~edge & ~centre,
              "no edge lines, shoulder stands out": ~edge & contrast,
              "no edge lines, shoulder like the asphalt": ~edge & ~contrast}
    print(f"{args.data} ({args.split}): {len(ids)} roads, {B.shape[0]} network(s), through the LSTM over 8-frame "
          "windows; bias = a road's mean error in d (positive: read to the left), 95 % interval over roads and networks\n")
    print("| roads | n | mean bias d [m] | RMS of the roads' biases [m] | residual [m] | RMSE d [m] |\n"
          "|---|---:|---:|---:|---:|---:|")
    for name, keep in groups.items():
        if not keep.any():
            print(f"| {name} | 0 | — | — | — | — |")
            continue
        arm = Arm(B[:, keep], seeds=tuple(range(B.shape[0])), trained=B.shape[0] > 1)
        mean = mean_interval(arm).text() if keep.sum() > 1 else f"{B[:, keep].mean():+.3f}"
        print(f"| {name} | {int(keep.sum())} | {mean} | {np.sqrt((B[:, keep] ** 2).mean()):.3f} | "
              f"{np.sqrt(R[:, keep].mean()):.3f} | {np.sqrt(M[:, keep].mean()):.3f} |")


if __name__ == "__main__":
    main()
