"""Reading a run folder: every artefact is optional, and what is absent is recorded, not raised.

Layout (what ``attclf reproduce`` writes; see ``docs/report.md``)::

    results.json                normal scenario, all methods (``attclf evaluate`` format)
    results_sun-glare.json      the robustness suite (V-E2E, att-CLF (image) with/without UP)
    results_obstacles.json      the obstacle suite (``attclf evaluate --scenario obstacles``), if run
    obstacle_reference.json     its lane-keeping reference: the same episodes without obstacles
    obstacle_tracks.json        paths of a few obstacle episodes for the top-view figure
    train/<kind>/history.csv    per-epoch training history (or history.json, or metrics.jsonl)
    attention_profile.png       Fig. 4a  (attclf.policies.attention.plot_attention_profile), att-CLF (image)
    attention_profile_state.png the same for att-CLF (state)
    uncertainty_density.png     Fig. 4b  (attclf.uncertainty.plot_propagation)
    frames/*.png                sample camera frames
    drives/*.gif                animated drives (MP4 also accepted)
    notes.md                    free-text notes, rendered into the report
    stages.json                 the run's config (``config``) and finished stages; its ``perception``
                                decides the seed blocks (:meth:`RunFolder.seed_block`)
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from attclf.errors import UserError
from attclf.methods import (
    COMPARISON_NAMES,
    IMAGE_KINDS,
    POLICY_KINDS,
    ROBUSTNESS_NAMES,
    policy_kind,
    split_name,
)

RESULTS = "results.json"
RESULTS_GLARE = "results_sun-glare.json"
RESULTS_OBSTACLES = "results_obstacles.json"
OBSTACLE_REFERENCE = "obstacle_reference.json"  # attclf.experiments.obstacle_tracks.reference_results
OBSTACLE_TRACKS = "obstacle_tracks.json"  # attclf.experiments.obstacle_tracks.episode_tracks
ATTENTION_PROFILE = "attention_profile.png"
ATTENTION_PROFILE_STATE = "attention_profile_state.png"
UNCERTAINTY_DENSITY = "uncertainty_density.png"
NOTES = "notes.md"
STAGES = "stages.json"  # written by attclf reproduce (attclf.experiments.stages)
#: The seed block of the image policies of a run with ``perception: pretrained``: every image
#: policy of training seed k starts from seed k's perception stage (and ``+perception`` drives it).
PERCEPTION_BLOCK = "perception stage"
TRAIN_DIR = "train"
FRAMES_DIR = "frames"
DRIVES_DIR = "drives"

History = list[dict[str, float]]


@dataclass
class RunFolder:
    """What was found in a run folder.

    Attributes:
        root: the run folder.
        results: ``results.json`` parsed, or None.
        results_glare: ``results_sun-glare.json`` parsed, or None.
        results_obstacles: ``results_obstacles.json`` parsed, or None (a run without the obstacle
            suite: then nothing about obstacles is expected, or listed as missing).
        obstacle_reference, obstacle_tracks: ``obstacle_reference.json`` and
            ``obstacle_tracks.json`` parsed, or None.
        histories: ``{policy kind: per-epoch records}`` (each record: ``epoch``, ``train_loss``,
            ``val_loss``, ... as numbers).
        frames, drives: image / animation files, relative to ``root``.
        notes: the text of ``notes.md``, or None.
        config: the run's reproduce config from ``stages.json``, or None (plain ``attclf evaluate``
            results, or an unreadable record).
        missing: one human-readable line per expected artefact that is absent or unreadable.
        lane_keeping: the folder is a lane-keeping run (a ``results.json``, or no obstacle
            results either); False for a run of the obstacle suite alone, which expects none
            of the lane-keeping artefacts.
    """

    root: Path
    results: dict[str, Any] | None = None
    results_glare: dict[str, Any] | None = None
    results_obstacles: dict[str, Any] | None = None
    obstacle_reference: dict[str, Any] | None = None
    obstacle_tracks: dict[str, Any] | None = None
    histories: dict[str, History] = field(default_factory=dict)
    frames: list[str] = field(default_factory=list)
    drives: list[str] = field(default_factory=list)
    notes: str | None = None
    config: dict[str, Any] | None = None
    missing: list[str] = field(default_factory=list)
    lane_keeping: bool = True

    def controllers(self, glare: bool = False) -> dict[str, dict[str, Any]]:
        """``controllers`` of the normal (or sun-glare) results; empty when that file is absent."""
        res = self.results_glare if glare else self.results
        return dict((res or {}).get("controllers") or {})

    def seed_block(self, name: str) -> str:
        """The seed block of controller ``name`` (:class:`attclf.report.stats.Arm`): with
        ``perception: pretrained`` in the run's config, :data:`PERCEPTION_BLOCK` for an image
        policy (its variants included) and for the modular ``+perception`` row; ``""`` otherwise
        (state policies, nmpc, clf, unknown names, results without a run config)."""
        if (self.config or {}).get("perception") != "pretrained":
            return ""
        try:
            base, variant, _ = split_name(name)
            kind = policy_kind(base)
            shares = kind in IMAGE_KINDS or (variant == "perception" and kind is not None)
        except (KeyError, ValueError):
            return ""
        return PERCEPTION_BLOCK if shares else ""

    def has(self, rel: str) -> bool:
        """Whether ``rel`` (relative to the run folder) is a file."""
        return (self.root / rel).is_file()


class ResultsFileError(UserError):
    """A results file that is absent, unreadable or not in the ``attclf evaluate`` format."""


def read_results(path: Path) -> dict[str, Any]:
    """A parsed ``results.json``.

    Raises:
        ResultsFileError: absent, not valid JSON (e.g. a half-written file) or without a
            ``controllers`` object.
    """
    if not path.is_file():
        raise ResultsFileError(f"{path}: not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsFileError(f"{path}: unreadable: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("controllers"), dict):
        raise ResultsFileError(f"{path}: no 'controllers' object")
    return data


def _read_results(path: Path, missing: list[str]) -> dict[str, Any] | None:
    """:func:`read_results`, with a problem recorded in ``missing`` instead of raised: a
    half-written file from an interrupted run must not take the whole report down."""
    try:
        return read_results(path)
    except ResultsFileError as exc:
        missing.append(f"{path.name} ({str(exc).removeprefix(f'{path}: ')})")
        return None


def _read_config(path: Path) -> dict[str, Any] | None:
    """The ``config`` object of a ``stages.json``; None when absent or unreadable (the report then
    pairs no methods on a shared upstream stage: the cautious side)."""
    try:
        config = json.loads(path.read_text()).get("config")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return None
    return config if isinstance(config, dict) else None


def _number(value: Any) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _clean(records: list[dict[str, Any]]) -> History:
    """Keep numeric fields only (CSV gives strings, empty cells for absent terms)."""
    out: History = []
    for rec in records:
        row = {k: x for k, v in rec.items() if (x := _number(v)) is not None}
        if "epoch" in row:
            out.append(row)
    return out


def read_history(folder: Path) -> History | None:
    """Per-epoch records of one training folder, from ``history.csv``, ``history.json`` (a list
    of records or a dict of columns) or the ``epoch`` records of ``metrics.jsonl``; None if none
    of them is there."""
    if (p := folder / "history.csv").is_file():
        with p.open(newline="") as f:
            return _clean(list(csv.DictReader(f)))
    if (p := folder / "history.json").is_file():
        data = json.loads(p.read_text())
        if isinstance(data, dict) and isinstance(data.get("history"), list):
            data = data["history"]
        if isinstance(data, dict):
            n = max((len(v) for v in data.values() if isinstance(v, list)), default=0)
            data = [{k: v[i] for k, v in data.items() if isinstance(v, list) and i < len(v)} for i in range(n)]
        return _clean(list(data))
    if (p := folder / "metrics.jsonl").is_file():
        recs = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
        return _clean([r for r in recs if r.get("kind") == "epoch"])
    return None


def _files(root: Path, sub: str, suffixes: tuple[str, ...]) -> list[str]:
    folder = root / sub
    if not folder.is_dir():
        return []
    return sorted(p.relative_to(root).as_posix() for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in suffixes)


def _read_json(path: Path, missing: list[str]) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        missing.append(f"{path.name} (unreadable: {exc})")
        return None
    if not isinstance(data, dict):
        missing.append(f"{path.name} (not a JSON object)")
        return None
    return data


def _load_obstacles(run: RunFolder) -> None:
    """The obstacle suite's files: expected only once ``results_obstacles.json`` is there."""
    if not (run.root / RESULTS_OBSTACLES).exists():
        return
    run.results_obstacles = _read_results(run.root / RESULTS_OBSTACLES, run.missing)
    for name, attr in ((OBSTACLE_REFERENCE, "obstacle_reference"), (OBSTACLE_TRACKS, "obstacle_tracks")):
        if run.has(name):
            setattr(run, attr, _read_json(run.root / name, run.missing))
        else:
            run.missing.append(f"{name} (not found)")


def load_run(run_dir: str | Path) -> RunFolder:
    """Read what there is in ``run_dir``; raises only when ``run_dir`` itself is not a folder."""
    root = Path(run_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"run folder {str(root)!r} does not exist or is not a folder")
    run = RunFolder(root=root)
    # A run of the obstacle suite alone (attclf reproduce --preset obstacles) expects none of
    # the lane-keeping artefacts: only what is there of them is read.
    lane_keeping = (root / RESULTS).exists() or not (root / RESULTS_OBSTACLES).exists()
    run.lane_keeping = lane_keeping
    if lane_keeping:
        run.results = _read_results(root / RESULTS, run.missing)
        run.results_glare = _read_results(root / RESULTS_GLARE, run.missing)
    _load_obstacles(run)
    for res, fname, names in ((run.results, RESULTS, list(COMPARISON_NAMES)),
                              (run.results_glare, RESULTS_GLARE, list(ROBUSTNESS_NAMES))):
        if res is not None:
            run.missing += [f"{fname}: controller {n!r} (not evaluated)" for n in names
                            if n not in res["controllers"]]

    train = root / TRAIN_DIR
    kinds = list(POLICY_KINDS) if lane_keeping else []
    if train.is_dir():
        kinds += sorted(p.name for p in train.iterdir() if p.is_dir() and p.name not in kinds)
    for kind in kinds:
        try:
            hist = read_history(train / kind)
        except (OSError, ValueError, TypeError) as exc:
            run.missing.append(f"{TRAIN_DIR}/{kind}/history (unreadable: {exc})")
            continue
        if hist is None:
            run.missing.append(f"{TRAIN_DIR}/{kind}/history.csv (not found)")
        elif not hist:
            run.missing.append(f"{TRAIN_DIR}/{kind}/history (no epoch records)")
        else:
            run.histories[kind] = hist

    for rel in (ATTENTION_PROFILE, ATTENTION_PROFILE_STATE, UNCERTAINTY_DENSITY):
        if not run.has(rel) and lane_keeping:
            run.missing.append(f"{rel} (not found)")
    run.frames = _files(root, FRAMES_DIR, (".png", ".jpg", ".jpeg"))
    if not run.frames and lane_keeping:
        run.missing.append(f"{FRAMES_DIR}/*.png (no sample frames)")
    # attclf drive's default name is drive_<controller>.gif; accept those at the top level too.
    run.drives = _files(root, DRIVES_DIR, (".gif", ".mp4", ".webm")) + sorted(
        p.name for p in root.glob("drive*") if p.is_file() and p.suffix.lower() in (".gif", ".mp4", ".webm"))
    if not run.drives and lane_keeping:
        run.missing.append(f"{DRIVES_DIR}/*.gif (no drives)")
    if (p := root / NOTES).is_file():
        run.notes = p.read_text()
    run.config = _read_config(root / STAGES)
    return run
