"""The resume sidecar of an evaluation: one JSON line per finished episode, checked on read.

Each row carries the identity of the run that wrote it: ``key`` (a hash of the controller's
spec, checkpoint bytes included, the suite and the record layout), ``seed`` (the episode's
env seed) and ``schema`` (the record layout, ``RECORD_VERSION``). On resume, rows of another
key (another controller, or the suite changed: ``--steps``, ``--dt``, ...) are not reused and
are counted as such; rows of this run's keys are validated (types, step counts, finite and
plausible values) and a malformed one is refused, naming the file, the line and the field,
before any episode runs. Only the last line may be cut short (an interrupted write).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from attclf.evaluation.controllers import EvaluationError
from attclf.evaluation.suite import SuiteConfig

__all__ = ["RECORD_VERSION", "Resume", "check_record", "read_sidecar", "sidecar_row"]

#: Part of every row's identity: rows of another episode-record layout are not reused.
RECORD_VERSION = 2


@dataclass
class Resume:
    """What a sidecar offers a run.

    Attributes:
        records: ``(key, episode index) -> record`` of this run's keys, validated.
        foreign: rows written for another controller or suite (not reused).
        cut: 1 when the last line was cut short by an interruption, else 0.
    """

    records: dict[tuple[str, int], dict] = field(default_factory=dict)
    foreign: int = 0
    cut: int = 0

    def describe(self, path: Path, kept: int) -> str:
        """One line: what of ``path`` is kept (``kept`` of the records) and what is not."""
        parts = [f"resuming from {path}: {kept} episode record(s) kept"]
        if self.foreign:
            parts.append(f"{self.foreign} written for another controller or suite (a changed --steps, --dt, "
                         f"--scenario or checkpoint) are not reused")
        if len(self.records) > kept:
            parts.append(f"{len(self.records) - kept} without the trajectories --record-episodes asks for are rerun")
        if self.cut:
            parts.append("1 line cut short by an interruption is ignored")
        return "; ".join(parts)


def sidecar_row(key: str, episode: int, name: str, seed: int, record: dict) -> dict:
    """The row of one finished episode."""
    return {"key": key, "episode": int(episode), "name": name, "seed": int(seed), "schema": RECORD_VERSION,
            "record": record}


def write_row(sink: IO[str], row: dict) -> None:
    """Append ``row`` as one line and flush (an interruption loses at most this line)."""
    sink.write(json.dumps(row) + "\n")
    sink.flush()


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_record(rec: Any, suite: SuiteConfig, seed: int) -> str | None:
    """The first problem of episode record ``rec`` for ``suite`` (episode ``seed``) as
    ``"field: problem"``, or None when it is well formed. Evaluation runs in intervention
    mode, so every episode has ``suite.steps`` steps, unless a collision with an obstacle ended
    it; ``|d|`` lies in ``[0, lane width]``."""
    if not isinstance(rec, dict):
        return f"record: expected an object, got {type(rec).__name__}"
    if rec.get("seed") != seed or not _is_int(rec.get("seed")):
        return f"record.seed: {rec.get('seed')!r}, the episode's seed is {seed}"
    width = suite.env_config(render=False).road.width
    if suite.obstacles is not None:
        problem = _obstacle_problem(rec)
        if problem is not None:
            return problem
    crashed = suite.obstacles is not None and rec["collisions"] > 0
    for name, lo, hi in (("abs_d", 0.0, width), ("step_ms", 0.0, math.inf)):
        values = rec.get(name)
        if not isinstance(values, list):
            return f"record.{name}: expected a list, got {type(values).__name__}"
        if not (1 <= len(values) <= suite.steps if crashed else len(values) == suite.steps):
            return f"record.{name}: {len(values)} steps, the suite has {suite.steps}"
        bad = next((k for k, v in enumerate(values) if not (_is_num(v) and lo <= v <= hi)), None)
        if bad is not None:
            return f"record.{name}: step {bad}'s value {values[bad]!r} is not a finite number in [{lo:g}, {hi:g}]"
    if not (_is_int(rec.get("interventions")) and 0 <= rec["interventions"] <= suite.steps):
        return f"record.interventions: {rec.get('interventions')!r} is not an integer in [0, {suite.steps}]"
    first = rec.get("first_exit")
    if not (first is None or (_is_int(first) and 0 <= first < suite.steps)):
        return f"record.first_exit: {first!r} is not null or a step index < {suite.steps}"
    smooth = rec.get("smoothness")
    # NaN is how a metric of too short an episode reads; anything but a number is malformed.
    if not isinstance(smooth, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                               for v in smooth.values()):
        return f"record.smoothness: {smooth!r} is not an object of numbers"
    if not isinstance(rec.get("scene"), dict):
        return f"record.scene: expected an object, got {type(rec.get('scene')).__name__}"
    if "trajectory" in rec and not isinstance(rec["trajectory"], dict):
        return f"record.trajectory: expected an object, got {type(rec['trajectory']).__name__}"
    return None


def _obstacle_problem(rec: dict) -> str | None:
    """The first problem of the obstacle fields of a record (:func:`attclf.evaluation.metrics.obstacle_metrics`)."""
    if not (_is_int(rec.get("collisions")) and rec["collisions"] in (0, 1)):
        return f"record.collisions: {rec.get('collisions')!r} is not 0 or 1 (a collision ends the episode)"
    for name in ("steps_away", "obstacles", "obstacles_passed"):
        if not (_is_int(rec.get(name)) and rec[name] >= 0):
            return f"record.{name}: {rec.get(name)!r} is not an integer >= 0"
    if rec["obstacles_passed"] > rec["obstacles"]:
        return f"record.obstacles_passed: {rec['obstacles_passed']} of {rec['obstacles']} obstacles"
    for name in ("min_clearance", "mean_abs_d_away"):
        v = rec.get(name, "missing")
        if not (v is None or (_is_num(v) and v >= 0)):
            return f"record.{name}: {v!r} is not null or a finite number >= 0"
    return None


def read_sidecar(path: Path, keys: Mapping[str, str], suite: SuiteConfig) -> Resume:
    """The rows of ``path`` for this run: ``keys`` maps each resumable controller's key to its
    name. :class:`EvaluationError` naming ``path``, the line and the field for a malformed row."""
    out = Resume()
    if not path.is_file():
        return out
    lines = path.read_text().splitlines()
    for no, line in enumerate(lines, 1):
        where = f"{path}, line {no}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            if no == len(lines):  # the write an interruption cut short
                out.cut = 1
                continue
            raise EvaluationError(f"{where}: not JSON ({exc.msg}); remove the file or rerun with --resume false") from exc
        problem = _row_problem(row, keys, suite)
        if problem == "foreign":
            out.foreign += 1
            continue
        if problem is not None:
            raise EvaluationError(f"{where}: {problem}; remove the file or rerun with --resume false")
        out.records[(row["key"], row["episode"])] = row["record"]
    return out


def _row_problem(row: Any, keys: Mapping[str, str], suite: SuiteConfig) -> str | None:
    if not isinstance(row, dict):
        return f"expected an object, got {type(row).__name__}"
    if not isinstance(row.get("key"), str):
        return f"key: {row.get('key')!r} is not a string"
    if row["key"] not in keys:
        return "foreign"
    if row.get("schema") != RECORD_VERSION:
        return f"schema: {row.get('schema')!r}, this reader writes {RECORD_VERSION}"
    ep = row.get("episode")
    if not (isinstance(ep, int) and _is_int(ep) and 0 <= ep < suite.episodes):
        return f"episode: {ep!r} is not an index in [0, {suite.episodes})"
    seed = suite.seeds[ep]
    if row.get("seed") != seed or not _is_int(row.get("seed")):
        return f"seed: {row.get('seed')!r}, episode {ep} of the suite has seed {seed}"
    problem = check_record(row.get("record"), suite, seed)
    return None if problem is None else f"{problem} (controller {keys[row['key']]!r})"
