"""``attclf evaluate``: closed-loop evaluation of controllers over a fixed held-out suite.

    attclf evaluate --controller nmpc --controller clf --episodes 10
    attclf evaluate --controller att-clf-image --controller att-clf-image+up \\
        --checkpoint att-clf-image=runs/demo/att_clf_image.pt --scenario sun-glare

Writes results.json (layout in docs/evaluation.md) and prints a Table-1-style summary. The
logic lives in :mod:`attclf.evaluation`; this module only parses flags.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

from attclf.config import add_dataclass_args, dataclass_from_args
from attclf.evaluation import (CONTROLLER_NAMES, DEFAULT_UP_SAMPLES, ControllerSpec, EvaluationError, SuiteConfig,
                               evaluate_controllers, parse_controllers, partial_path_for, write_results)
from attclf.evaluation.runner import _read_partial

__all__ = ["EvaluateConfig", "evaluate", "format_table", "main"]


@dataclass(frozen=True)
class EvaluateConfig:
    """How to run an evaluation (what to run is the suite and the controllers).

    Attributes:
        output: path of results.json.
        workers: worker processes; 0 = one per CPU core; 1 = in the calling process.
        record_episodes: store the trajectories (d, mu, u, attention) of the first K episodes.
        uncertainty: samples N of uncertainty propagation for a bare "+up" suffix.
        resume: reuse finished episodes from the sidecar <output>.partial.jsonl.
        progress: show a progress bar.
    """

    output: str = "results.json"
    workers: int = 0
    record_episodes: int = 0
    uncertainty: int = DEFAULT_UP_SAMPLES
    resume: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.output:
            raise ValueError("EvaluateConfig.output must be a path")
        if not (isinstance(self.workers, int) and self.workers >= 0):
            raise ValueError(f"EvaluateConfig.workers must be an int >= 0, got {self.workers!r}")
        if not (isinstance(self.record_episodes, int) and self.record_episodes >= 0):
            raise ValueError(f"EvaluateConfig.record_episodes must be an int >= 0, got {self.record_episodes!r}")
        if not (isinstance(self.uncertainty, int) and self.uncertainty >= 1):
            raise ValueError(f"EvaluateConfig.uncertainty must be an int >= 1, got {self.uncertainty!r}")


def evaluate(specs: list[ControllerSpec], suite: SuiteConfig, cfg: EvaluateConfig = EvaluateConfig()) -> dict:
    """Evaluate, write ``cfg.output`` and remove the resume sidecar; returns the results dict."""
    partial = partial_path_for(cfg.output)
    if not cfg.resume and partial.exists():
        partial.unlink()
    results = evaluate_controllers(specs, suite, workers=cfg.workers, progress=cfg.progress,
                                   record_episodes=cfg.record_episodes, partial_path=partial)
    write_results(cfg.output, results)
    partial.unlink(missing_ok=True)
    return results


def format_table(results: dict) -> str:
    """A plain-text table: one row per controller (Table 1 plus Table 2's columns)."""
    head = (f"{'controller':<22} {'obs':<5} {'mean|d| m':>9} {'AUC':>6} {'interv/ep':>9} {'off-lane':>8} "
            f"{'|du_w| rad/s':>12} {'infer ms med':>12} {'p95':>7}")
    lines = [head, "-" * len(head)]
    for name, c in results["controllers"].items():
        lines.append(f"{name:<22} {c['observation']:<5} {c['mean_deviation_m']:>9.3f} {c['deviation_auc']:>6.3f} "
                     f"{c['interventions_per_episode']:>9.2f} {c['off_lane_rate']:>8.2f} "
                     f"{c['smoothness']['mean_abs_du_omega']:>12.4f} {c['inference_ms_median']:>12.2f} "
                     f"{c['inference_ms_p95']:>7.2f}")
    s = results["suite"]
    lines.append(f"suite {s['name']}: {s['episodes']} episodes x {s['steps']} steps (dt {s['dt']} s), seeds "
                 f"{s['seed']}..{s['seed'] + s['episodes'] - 1}, scenario {s['scenario']}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="attclf evaluate", description=__doc__.split("\n\n")[0],
        epilog=f"controllers: {', '.join(CONTROLLER_NAMES)}; e2e-clf and att-clf-image also as NAME+up "
               f"(uncertainty propagation, --uncertainty samples) or NAME+upN. Episode i uses env seed "
               f"--seed + i. See docs/evaluation.md.")
    p.add_argument("--controller", action="append", default=[], metavar="NAME",
                   help="controller to evaluate (repeat to compare several)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]PATH",
                   help="policy checkpoint of a learned controller; bare PATH if only one learned controller")
    add_dataclass_args(p, SuiteConfig)
    add_dataclass_args(p, EvaluateConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        suite = dataclass_from_args(ns, SuiteConfig)
        cfg = dataclass_from_args(ns, EvaluateConfig)
        specs = parse_controllers(ns.controller, ns.checkpoint, cfg.uncertainty)
    except ValueError as exc:
        print(f"attclf evaluate: error: {exc}", file=sys.stderr)
        return 2
    if suite.overlaps_training:
        print(f"attclf evaluate: warning: --seed {suite.seed} < 1000000: the suite may share episode seeds with "
              f"training data (seeds from 0 upward)", file=sys.stderr)
    partial = partial_path_for(cfg.output)
    if cfg.resume and partial.exists():
        print(f"attclf evaluate: resuming from {partial} ({len(_read_partial(partial))} episode records)",
              file=sys.stderr)
    t0 = time.perf_counter()
    try:
        results = evaluate(specs, suite, cfg)
    except EvaluationError as exc:
        print(f"attclf evaluate: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nattclf evaluate: interrupted; finished episodes are kept in {partial}; rerun the same command "
              f"to resume", file=sys.stderr)
        return 130
    print(format_table(results))
    print(f"wrote {cfg.output} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
