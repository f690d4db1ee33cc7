"""The results of a suite: results.json assembled from episode records, written, read, and
printed as a table; the output path checked before any episode runs."""

from __future__ import annotations

import json
import os
from pathlib import Path

from attclf import atomic
from attclf.evaluation.controllers import EvaluationError
from attclf.evaluation.metrics import lambda_grid, summarize
from attclf.evaluation.suite import SuiteConfig, versions
from attclf.workers import WorkerError


def check_output(output: str) -> None:
    """``EvaluationError`` unless ``output`` can be written as a file (checked before any episode)."""
    path = Path(output)
    if path.is_dir():
        raise EvaluationError(f"--output {output!r} is a directory; give the path of the results file, "
                              f"e.g. {path / 'results.json'}")
    parent = path.parent if str(path.parent) else Path(".")
    existing = next((p for p in (parent, *parent.parents) if p.exists()), Path("."))
    if not existing.is_dir():
        raise EvaluationError(f"--output {output!r}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise EvaluationError(f"--output {output!r}: {existing} is not writable")


def assemble_results(entries: list, suite: SuiteConfig, records: list[list[dict]],
                     device: str = "cpu") -> dict:
    """The results.json dict from per-controller episode records (suite order); ``device``:
    where the learned controllers ran."""
    lambdas = lambda_grid()
    out = {"suite": {**suite.describe(), "versions": versions(), "device": device}, "controllers": {}}
    for entry, recs in zip(entries, records):
        seeds = [int(r["seed"]) for r in recs]
        if seeds != suite.seeds:  # the comparison is paired: same episodes for every controller
            raise WorkerError(f"controller {entry.name!r}: episode seeds {seeds} are not the suite's {suite.seeds}")
        item = {"observation": entry.observation, "spec": entry.spec, **summarize(recs, lambdas)}
        trajs = [{"seed": r["seed"], **r["trajectory"]} for r in recs if "trajectory" in r]
        if trajs:
            item["trajectories"] = trajs
        out["controllers"][entry.name] = item
    return out


def write_results(path: str | Path, results: dict) -> Path:
    """Write results.json atomically (a crash mid-write keeps the previous file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic.write_json(path, results, indent=1)


def read_results(path: str | Path) -> dict:
    """Read a results.json written by :func:`write_results`."""
    return json.loads(Path(path).read_text())


def format_table(results: dict) -> str:
    """A plain-text table: one row per controller (Table 1 plus Table 2's columns)."""
    head = (f"{'controller':<22} {'obs':<5} {'mean|d| m':>9} {'to exit':>7} {'AUC':>6} {'interv/ep':>9} "
            f"{'off-lane':>8} {'|du_w| rad/s':>12} {'infer ms med':>12} {'p95':>7}")
    lines = [head, "-" * len(head)]
    for name, c in results["controllers"].items():
        lines.append(f"{name:<22} {c['observation']:<5} {c['mean_deviation_m']:>9.3f} "
                     f"{c['mean_deviation_until_exit_m']:>7.3f} {c['deviation_auc']:>6.3f} "
                     f"{c['interventions_per_episode']:>9.2f} {c['off_lane_rate']:>8.2f} "
                     f"{c['smoothness']['mean_abs_du_omega']:>12.4f} {c['inference_ms_median']:>12.2f} "
                     f"{c['inference_ms_p95']:>7.2f}")
    with_obstacles = {n: c for n, c in results["controllers"].items() if "collisions_per_episode" in c}
    if with_obstacles:
        head = (f"{'controller':<22} {'collisions/ep':>13} {'min clear m':>11} {'mean min clear m':>16} "
                f"{'mean|d| away m':>14} {'passed':>6}")
        lines += ["", head, "-" * len(head)]
        opt = lambda v, w: f"{v:>{w}.3f}" if v is not None else f"{'-':>{w}}"  # noqa: E731
        for name, c in with_obstacles.items():
            lines.append(f"{name:<22} {c['collisions_per_episode']:>13.2f} {opt(c['min_clearance_m'], 11)} "
                         f"{opt(c['mean_min_clearance_m'], 16)} {opt(c['mean_deviation_away_m'], 14)} "
                         f"{opt(c['passed_rate'], 6)}")
    s = results["suite"]
    lines.append(f"suite {s['name']}: {s['episodes']} episodes x {s['steps']} steps (dt {s['dt']} s), seeds "
                 f"{s['seed']}..{s['seed'] + s['episodes'] - 1}, scenario {s['scenario']}")
    return "\n".join(lines)
