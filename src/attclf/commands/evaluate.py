"""``attclf evaluate``: closed-loop evaluation of controllers over a fixed held-out suite.

    attclf evaluate --controller nmpc --controller clf --episodes 10
    attclf evaluate --controller att-clf-image --controller att-clf-image+up \\
        --checkpoint att-clf-image=runs/demo/train/att_clf_image/best.pt --scenario sun-glare
    attclf evaluate --controller att-clf-state+perception \
        --checkpoint att-clf-state=runs/demo/train/att_clf_state/best.pt \
        --perception runs/demo/train/perception/perception.pt

Writes results.json (layout in docs/evaluation.md) and prints a Table-1-style summary. The
logic lives in :mod:`attclf.evaluation`; this module parses flags and builds the controllers
from their names through :mod:`attclf.methods`.
"""

from __future__ import annotations

import argparse
import sys
import time

from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.errors import UserError
from attclf.evaluation.controllers import EvaluationError, parse_controllers
from attclf.evaluation.runner import (
    EvaluateConfig,
    evaluate,
    format_table,
    partial_path_for,
)
from attclf.evaluation.suite import HELDOUT_SEED, SuiteConfig
from attclf.methods import CONTROLLER_NAMES, ORACLE_NAMES, PERCEPTION_NAMES, UP_NAMES

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="attclf evaluate", description=__doc__.split("\n\n")[0],
        epilog=f"controllers: {', '.join(CONTROLLER_NAMES)}; {', '.join(UP_NAMES)} also as NAME+up "
               f"(uncertainty propagation, --uncertainty samples) or NAME+upN; {', '.join(ORACLE_NAMES)} also as "
               f"NAME+oracle (true d, mu, kappa into the policy's QP); {', '.join(PERCEPTION_NAMES)} also as "
               f"NAME+perception (a perception stage's camera estimates into the state policy, --perception). "
               f"Episode i uses env seed --seed + i. "
               f"Episodes run in lockstep chunks of --batch (--runner episode: one at a time). "
               f"See docs/evaluation.md.")
    p.add_argument("--controller", action="append", default=[], metavar="NAME",
                   help="controller to evaluate (repeat to compare several)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]PATH",
                   help="policy checkpoint of a learned controller; bare PATH if only one learned controller")
    p.add_argument("--perception", default=None, metavar="PATH",
                   help="the perception stage's perception.pt that NAME+perception runs its state policy on "
                        "(<run>/train/perception[@k]/perception.pt)")
    p.add_argument("--allow-training-seeds", action="store_true",
                   help=f"allow a --seed below {HELDOUT_SEED} (the suite then drives training roads and scenes)")
    add_dataclass_args(p, SuiteConfig)
    add_dataclass_args(p, EvaluateConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    partial = None
    try:
        suite, cfg, specs = _inputs(ns)
        partial = partial_path_for(cfg.output) if cfg.output else None
        t0 = time.perf_counter()
        results = evaluate({s.name: s for s in specs}, suite, cfg)
    except (UserError, ValueError) as exc:
        print(f"attclf evaluate: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        kept = f"finished episodes are kept in {partial}; " if partial is not None else ""
        print(f"\nattclf evaluate: interrupted; {kept}rerun the same command to resume", file=sys.stderr)
        return 130
    print(format_table(results))
    if cfg.output:
        print(f"wrote {cfg.output} in {time.perf_counter() - t0:.1f} s")
    return 0


def _inputs(ns: argparse.Namespace) -> tuple[SuiteConfig, EvaluateConfig, list]:
    """The suite, the run config and the controller specs of the flags; a suite inside the
    training seed range is an error unless ``--allow-training-seeds``."""
    suite = dataclass_from_args(ns, SuiteConfig)
    cfg = dataclass_from_args(ns, EvaluateConfig)
    specs = parse_controllers(ns.controller, ns.checkpoint, cfg.uncertainty, dt=suite.dt, perception=ns.perception)
    if suite.overlaps_training and not ns.allow_training_seeds:
        raise EvaluationError(f"--seed {suite.seed} is inside the training seed range [0, {HELDOUT_SEED}): the "
                              f"suite would drive training roads and scenes; use --seed >= {HELDOUT_SEED}, or "
                              f"--allow-training-seeds if that is meant")
    return suite, cfg, specs


if __name__ == "__main__":
    sys.exit(main())
