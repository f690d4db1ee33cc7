"""A run folder's identity and guards: one writer at a time, resume only what the folder holds,
train on finite data only."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import torch

from attclf import atomic, runlock
from attclf.policies.checkpoint import CheckpointError
from attclf.training.batches import Windows
from attclf.training.config import RESUME_MAY_CHANGE, TrainConfig, TrainingError

LOCK_NAME = "train.lock"


def run_lock(folder: Path) -> contextlib.AbstractContextManager[Path]:
    """Hold ``folder/train.lock`` for the block (:func:`attclf.runlock.run_lock`). A second
    ``attclf train`` into the same folder fails at once with the holder's pid; the kernel drops
    the lock when its process ends, however it ends."""
    return runlock.run_lock(folder, "attclf train", LOCK_NAME, TrainingError)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_identity(dataset: Windows) -> dict[str, Any]:
    """What identifies the data a run trains on: the sha256 of each dataset folder's
    ``manifest.json`` (or of a bare chunk file) for ``attclf generate`` data, the config of the
    synthetic dataset, and the number of windows."""
    from attclf.training.synthetic import SyntheticLaneDataset

    ident: dict[str, Any] = {"windows": len(dataset)}
    if isinstance(dataset, SyntheticLaneDataset):
        ident["synthetic"] = dataclasses.asdict(dataset.config)
        return ident
    files = [Path(f) for f in getattr(dataset, "files", [])]
    sources: dict[str, str] = {}
    for f in files:
        manifest = f.parent / "manifest.json"
        if manifest.is_file():
            sources.setdefault(f"{f.parent.name}/manifest.json", _sha256_file(manifest))
        else:
            sources.setdefault(f.name, _sha256_file(f))
    if sources:
        ident["sha256"] = dict(sorted(sources.items()))
    else:
        ident["type"] = type(dataset).__name__
    split = getattr(dataset, "split", None)
    if split is not None:
        ident["split"] = split
    return ident


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """``"field: stored != now"`` for every leaf where two ``asdict`` trees differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in config_diff(a.get(k), b.get(k), f"{prefix}{k}.")]
    norm = lambda x: tuple(x) if isinstance(x, list) else x  # noqa: E731
    return [] if norm(a) == norm(b) else [f"{prefix[:-1]}: {a!r} != {b!r}"]


def check_resumable(ckpt: dict, cfg: TrainConfig, data: dict[str, Any]) -> None:
    """Refuse a resume whose config (other than :data:`RESUME_MAY_CHANGE`) or data differ from
    the checkpoint's, naming the differing fields. A field the checkpoint's config lacks (one
    added to :class:`TrainConfig` since) counts as equal when this config keeps its default,
    the value that leaves training as it was."""
    stored = dict(ckpt.get("train_config") or {})
    now = dataclasses.asdict(cfg)
    for key in RESUME_MAY_CHANGE:
        stored.pop(key, None)
        now.pop(key, None)
    defaults = dataclasses.asdict(TrainConfig())
    for key in set(now) - set(stored):
        if now[key] == defaults[key]:
            del now[key]
    diff = config_diff(stored, now)
    if diff:
        raise CheckpointError("cannot resume: the checkpoint was trained with a different config ("
                              + "; ".join(diff[:8]) + ")")
    if "dataset" in ckpt:
        diff = config_diff(ckpt["dataset"], data)
        if diff:
            raise CheckpointError("cannot resume: the checkpoint was trained on a different dataset ("
                                  + "; ".join(diff[:8]) + ")")


def check_batch(batch: dict[str, torch.Tensor], where: str) -> None:
    """Raise :class:`TrainingError` naming the field, episode and step of the first non-finite
    value the loss would read: ``state`` anywhere (the networks' inputs), ``control`` in valid
    frames (invalid frames are masked out)."""
    valid = batch["valid"].to(torch.bool)
    for name, bad in (("state", ~torch.isfinite(batch["state"]).all(-1)),
                      ("control", ~torch.isfinite(batch["control"]).all(-1) & valid)):
        if bool(bad.any()):
            b, t = (int(i) for i in bad.nonzero()[0])
            episode = int(batch["episode"][b]) if "episode" in batch else "?"
            step = int(batch["step"][b, t]) if "step" in batch else t
            raise TrainingError(f"{where}: non-finite {name} in the data ({int(bad.sum())} frame(s); first: episode "
                                f"{episode}, step {step}, values {batch[name][b, t].tolist()}); fix or regenerate "
                                f"the dataset, or mark those frames valid = False")


def check_terms(terms: dict[str, torch.Tensor], where: str) -> None:
    """Raise :class:`TrainingError` naming the non-finite loss terms (before any backward pass,
    so the weights stay finite)."""
    bad = [k for k, v in terms.items() if not bool(torch.isfinite(v))]
    if bad:
        raise TrainingError(f"{where}: non-finite loss ({', '.join(f'{k} = {float(terms[k])}' for k in bad)}); "
                            f"training stopped, no checkpoint written from this step")


def write_config(folder: Path, cfg: TrainConfig) -> None:
    atomic.write_json(folder / "config.json", dataclasses.asdict(cfg))
