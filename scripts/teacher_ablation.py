"""The privileged teacher's ablation on a study run: att-CLF (image) of every training seed
trained exactly as ``reproduce`` trains it but without the teacher (``ReproduceConfig.teacher``
false), into ``RUN/untaught/``, and evaluated on the run's normal suite into
``RUN/results_untaught.json`` (rows named as the run's ``att-clf-image`` rows;
``scripts/study_differences.py`` reads either file).

usage: python scripts/teacher_ablation.py RUN train K [K ...]   (one process per group of seeds)
       python scripts/teacher_ablation.py RUN evaluate
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from attclf.evaluation import EvaluateConfig, evaluate
from attclf.experiments.config import ReproduceConfig
from attclf.experiments.plan import controller_specs, suite_config, train_config
from attclf.training import train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("what", choices=("train", "evaluate"))
    ap.add_argument("seeds", nargs="*", type=int)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = ReproduceConfig(preset="study", output=args.run, teacher=False)
    out = Path(args.run, "untaught")
    if args.what == "train":
        for k in args.seeds:
            t = train_config(cfg, "att_clf_image", k)
            name = "att_clf_image" + (f"@{k}" if k else "")
            t0 = time.perf_counter()
            train(dataclasses.replace(t, output=str(out / name), resume=False))
            print(f"untaught {name}: {time.perf_counter() - t0:.1f} s", flush=True)
        return
    specs = [dataclasses.replace(s, checkpoint=str(out / Path(s.checkpoint).parent.name / "best.pt"))
             for s in controller_specs(cfg, ("att-clf-image",))]
    missing = [s.checkpoint for s in specs if not Path(s.checkpoint).is_file()]
    if missing:
        raise SystemExit(f"train these seeds first: {', '.join(missing)}")
    evaluate(specs, suite_config(cfg, "normal"),
             EvaluateConfig(output=str(Path(args.run, "results_untaught.json")), workers=2))


if __name__ == "__main__":
    main()
