"""On-disk format of guided datasets: names, constants, the split rule, and checked file access.

The format is described for users in ``docs/dataset_schema.md`` ("File format"); this module
is the one place the code spells it out, so the writer and the reader cannot drift apart.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from attclf.errors import UserError
from attclf.state import DATASET

#: Bumped whenever a reader of the old layout would misread a new file.
FORMAT_VERSION = 1

#: Order of the columns of ``state`` (samples and files): [m, m, rad, m/s, rad, 1/m]; its
#: indices ``S, D, MU, V, DELTA, KAPPA`` are :mod:`attclf.state`'s.
STATE_FIELDS: tuple[str, ...] = DATASET.names

#: Codes of ``status/fallback`` (uint8); the names are :data:`attclf.control.nmpc.FallbackName`.
FALLBACKS: tuple[str, ...] = ("none", "shifted_plan", "safe_default")

#: Episode seeds of training data lie in ``[0, EVAL_SEED_START)``; closed-loop evaluation
#: draws its roads and scenes from seeds ``>= EVAL_SEED_START``, so no evaluation road or scene
#: was ever seen in training.
EVAL_SEED_START = 1_000_000

SPLITS: tuple[str, ...] = ("train", "val", "test")
MANIFEST = "manifest.json"
CHUNK_GLOB = "chunk-*.h5"
TMP_SUFFIX = ".tmp"

#: Per-frame datasets of a chunk file and their dtypes (``image`` is uint8 ``(N, 3, H, W)``).
FRAME_DATASETS: dict[str, str] = {
    "image": "uint8", "state": "float32", "control": "float32", "action": "float32", "valid": "bool",
    "disturbed": "bool", "episode": "int64", "step": "int64",
    "status/success": "bool", "status/return_status": "str", "status/fallback": "uint8",
    "status/iterations": "int32", "status/solve_ms": "float32",
}
#: Per-episode datasets of a chunk file (row ``j`` describes the chunk's ``j``-th episode).
EPISODE_DATASETS: tuple[str, ...] = ("episodes/id", "episodes/seed", "episodes/start", "episodes/length",
                                     "episodes/terminated", "episodes/failures", "episodes/scene")


class DatasetError(UserError):
    """A dataset file or folder is missing, corrupted, truncated or of another format."""


def chunk_name(index: int) -> str:
    """File name of chunk ``index`` (zero-padded so names sort in chunk order)."""
    return f"chunk-{index:06d}.h5"


def split_of(seed: int, fractions: tuple[float, ...]) -> str:
    """The split (``train``/``val``/``test``) of the episode with this seed.

    A hash of the seed alone decides, so an episode's split never depends on which other
    episodes exist, on the worker that made it, or on the frame; fractions are the expected
    shares of ``train, val, test``.
    """
    digest = hashlib.sha256(f"attclf-split:{int(seed)}".encode()).digest()
    u = int.from_bytes(digest[:8], "little") / 2.0**64
    edge = 0.0
    for name, frac in zip(SPLITS, fractions):
        edge += frac
        if u < edge:
            return name
    return SPLITS[-1]


def read_manifest(folder: Path) -> dict[str, Any]:
    """The folder's ``manifest.json``, checked for version; ``DatasetError`` naming the file otherwise."""
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: no manifest; is {folder} a folder written by `attclf generate`?") from exc
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable or corrupted manifest ({exc})") from exc
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version {manifest.get('format_version')!r}, this reader knows "
                           f"{FORMAT_VERSION}")
    return manifest


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON so that a reader sees the old file or the whole new one, never a part."""
    tmp = path.with_name(path.name + TMP_SUFFIX)
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def open_chunk(path: Path, rdcc_nbytes: int = 8 << 20) -> h5py.File:
    """Open a chunk file read-only and check it is complete and of this format.

    ``rdcc_nbytes``: HDF5's chunk cache per dataset [bytes]; the default holds several image
    chunks, so consecutive windows inside one chunk decompress it once.
    """
    try:
        f = h5py.File(path, "r", rdcc_nbytes=rdcc_nbytes)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file, truncated or corrupted ({exc})") from exc
    try:
        version = f.attrs.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetError(f"{path}: format_version {version!r}, this reader knows {FORMAT_VERSION}")
        if not f.attrs.get("complete", False):
            raise DatasetError(f"{path}: chunk is not marked complete (written by an interrupted run?)")
        missing = [k for k in (*FRAME_DATASETS, *EPISODE_DATASETS) if k not in f]
        if missing:
            raise DatasetError(f"{path}: missing datasets {missing}")
        n = int(f.attrs["n_frames"])
        bad = [k for k in FRAME_DATASETS if f[k].shape[0] != n]
        if bad:
            raise DatasetError(f"{path}: datasets {bad} do not have n_frames = {n} rows")
    except DatasetError:
        f.close()
        raise
    except (OSError, KeyError, ValueError) as exc:
        f.close()
        raise DatasetError(f"{path}: corrupted chunk file ({exc})") from exc
    return f


def episode_table(f: h5py.File) -> dict[str, np.ndarray]:
    """The chunk's per-episode columns (``id``, ``seed``, ``start``, ``length``, ...) as arrays."""
    try:
        return {k.split("/", 1)[1]: f[k][()] for k in EPISODE_DATASETS}
    except (OSError, KeyError) as exc:
        raise DatasetError(f"{f.filename}: corrupted episode table ({exc})") from exc
