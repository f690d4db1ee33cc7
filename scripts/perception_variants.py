"""Perception-stage variants on one run's data, scored on its test split.

Trains the demo preset's perception stage (``attclf.training.perception.demo_preset`` of the run's
policy config) with fields overridden per variant, then scores RMSE d, mu, kappa on the expert
data's test (and validation) split, and the perception frames' validation split, single-frame and through the LSTM (8-frame windows), by |d|
bin and road marking. One JSON line per variant is appended to ``--out``.

A dotted field sets a nested config field (``policy.backbone.readout=keypoints``); ``threads=N``
trains that variant on N torch threads (the printed wall time is its training's).

usage: python scripts/perception_variants.py RUN NAME[:field=value,...] [...] --out results.jsonl
       [--seed K] [--save DIR]   (RUN: a demo or study run folder with data/ and perception-frames/)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from attclf.data.perception import load_frames
from attclf.experiments.config import ReproduceConfig
from attclf.experiments.plan import perception_config
from attclf.training.perception import RESTART_STRIDE, fit, save_perception
from attclf.training.perception_scores import score, score_windows


def parse(spec: str) -> tuple[str, dict]:
    name, _, rest = spec.partition(":")
    fields: dict = {}
    for item in filter(None, rest.split(",")):
        key, value = item.split("=", 1)
        try:  # numbers, true/false, lists; anything else (a name, a path) stays a string
            fields[key] = json.loads(value)
        except json.JSONDecodeError:
            fields[key] = value
    return name, fields


def replaced(obj, fields: dict):
    """``obj`` (a dataclass) with ``fields`` replaced; a dotted name replaces a nested field."""
    top: dict = {}
    nested: dict[str, dict] = {}
    for key, value in fields.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, sub in nested.items():
        top[head] = replaced(getattr(obj, head), sub)
    return dataclasses.replace(obj, **top)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = perception_config(ReproduceConfig(preset="demo", output=args.run), args.seed)
    run = Path(args.run)
    frames, expert = load_frames(run / "perception-frames", "train"), load_frames(run / "data", "train")
    test, val = load_frames(run / "data", "test"), load_frames(run / "data", "val")
    pval = load_frames(run / "perception-frames", "val")
    for spec in args.variants:
        name, fields = parse(spec)
        cfg = replaced(base, fields)
        if cfg.restarts != 1:  # fit trains one network; a restart is its own variant
            raise SystemExit(f"{name}: restarts={cfg.restarts} is not a variant here; train restart r of "
                             f"seed K as seed=K+{RESTART_STRIDE}*r")
        torch.set_num_threads(cfg.threads)
        t0 = time.process_time()
        net, record, _ = fit(cfg, frames if cfg.frames else None, expert if cfg.data else None)
        cpu_s = time.process_time() - t0
        torch.set_num_threads(1)
        if args.save:
            Path(args.save, name).mkdir(parents=True, exist_ok=True)
            save_perception(Path(args.save, name, "perception.pt"), net, cfg, record)
        row = {"name": name, "fields": fields, "steps": cfg.steps, "train_s": record["train_s"],
               "cpu_s": round(cpu_s, 1), "final": record["final"],
               "test_single": score(net, test), "test_lstm8": score_windows(net, test, 8),
               "val_single": score(net, val)["all"], "perception_val": score(net, pval)}
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
        one, win = row["test_single"], row["test_lstm8"]
        print(f"{name}: {cpu_s:.0f} cpu-s, {record['train_s']:.1f} s wall on {cfg.threads} thread(s); test single d {one['all']['d']:.3f} mu {one['all']['mu']:.3f} "
              f"kappa {one['all']['kappa']:.4f} (lane {one['lane_visible']['d']:.3f}); lstm8 d {win['all']['d']:.3f} "
              f"mu {win['all']['mu']:.3f} kappa {win['all']['kappa']:.4f} (lane {win['lane_visible']['d']:.3f}); "
              f"val single d {row['val_single']['d']:.3f}; perception val d {row['perception_val']['all']['d']:.3f}", flush=True)


if __name__ == "__main__":
    main()
