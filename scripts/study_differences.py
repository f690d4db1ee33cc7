"""Per-seed means and paired differences of a study run's rows, with the report's intervals.

Reads ``RUN/results.json`` (a ``reproduce`` run with several training seeds) and prints, for each
method, the mean deviation with its 95 % interval and the per-seed means; then, for each pair
given (default: the image policies against each other, the modular row and the oracle row), the
difference's mean, per-seed values and interval (``attclf.report.stats.difference_interval``),
blocked on seeds for the image policies, which share each seed's perception stage, and with
seeds drawn per method.

With ``--untaught``, the rows of ``RUN/results_untaught.json`` (``scripts/teacher_ablation.py``)
join as ``att-clf-image-untaught``, with the teacher's pairs.

usage: python scripts/study_differences.py RUN [--untaught] [--pair A:B ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from attclf.report.stats import Arm, difference_interval, mean_interval

#: Rows that start from their seed's perception stage (paired on seeds with each other).
IMAGE = ("v-e2e", "e2e-clf", "e2e-clf-uref", "att-clf-image", "att-clf-image+up", "att-clf-image+oracle",
         "att-clf-state+perception", "att-clf-image-untaught")
PAIRS = (("att-clf-image", "v-e2e"), ("att-clf-image", "e2e-clf"), ("att-clf-image", "e2e-clf-uref"),
         ("e2e-clf", "v-e2e"), ("att-clf-state+perception", "att-clf-image"), ("att-clf-state+perception", "v-e2e"),
         ("att-clf-image", "att-clf-image+oracle"), ("att-clf-image", "att-clf-image-untaught"),
         ("att-clf-image-untaught", "v-e2e"), ("att-clf-image-untaught", "e2e-clf"))


def arms(results: dict, rename: dict[str, str] | None = None) -> dict[str, Arm]:
    """One :class:`Arm` (seeds x episodes of mean |d|) per method of ``results["controllers"]``
    (a method named in ``rename`` under its new name)."""
    rename = rename or {}
    rows: dict[str, dict[int, dict[int, float]]] = {}
    for name, c in results["controllers"].items():
        base, _, k = name.partition("@")
        base = rename.get(base, base)
        rows.setdefault(base, {})[int(k or 0)] = {int(e["seed"]): e["mean_abs_d"] for e in c["episodes"]}
    out = {}
    for base, by_seed in rows.items():
        seeds = tuple(sorted(by_seed))
        episodes = sorted(by_seed[seeds[0]])
        X = np.array([[by_seed[k][e] for e in episodes] for k in seeds])
        out[base] = Arm(X, seeds, True, "perception" if base in IMAGE else "")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--untaught", action="store_true", help="join RUN/results_untaught.json")
    ap.add_argument("--pair", action="append", default=[], help="A:B, the difference A - B (repeatable)")
    args = ap.parse_args()
    found = arms(json.loads(Path(args.run, "results.json").read_text()))
    if args.untaught:
        found.update(arms(json.loads(Path(args.run, "results_untaught.json").read_text()),
                          {"att-clf-image": "att-clf-image-untaught"}))
    for name, a in found.items():
        m = mean_interval(a)
        print(f"{name:28s} {m.mean:.3f} [{m.lo:.3f}, {m.hi:.3f}]  per seed " + " ".join(f"{x:.3f}" for x in a.X.mean(1)))
    pairs = [tuple(p.split(":", 1)) for p in args.pair] or [p for p in PAIRS if p[0] in found and p[1] in found]
    for a, b in pairs:
        blocked = difference_interval(found[a], found[b])
        apart = difference_interval(Arm(found[a].X, found[a].seeds, True, ""), Arm(found[b].X, found[b].seeds, True, ""))
        per_seed = found[a].X.mean(1) - found[b].X.mean(1)
        print(f"{a} - {b}: {blocked.mean:+.3f} [{blocked.lo:+.3f}, {blocked.hi:+.3f}] "
              f"(seeds per method [{apart.lo:+.3f}, {apart.hi:+.3f}])  per seed " + " ".join(f"{x:+.3f}" for x in per_seed))


if __name__ == "__main__":
    main()
