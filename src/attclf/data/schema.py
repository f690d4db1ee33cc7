"""On-disk format of guided datasets: names, constants, the split rule, and checked file access.

The format is described for users in ``docs/dataset_schema.md`` ("File format"); this module
is the one place the code spells it out, so the writer and the reader cannot drift apart.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, MutableMapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from attclf import atomic
from attclf.errors import UserError
from attclf.state import DATASET

#: Bumped whenever a reader of the old layout would misread a new file (2: every chunk
#: carries the identity of the run that wrote it).
FORMAT_VERSION = 2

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
TMP_SUFFIX = atomic.TMP_MARK
#: What identifies the run that wrote a file: dataset kind, schema (``FORMAT_VERSION``), the
#: hash of the config fields that change the data, the seed of its first episode; a chunk adds
#: its index. Stored as ``identity/<field>`` attributes of every chunk file and as
#: ``identity`` in the manifest.
IDENTITY_FIELDS: tuple[str, ...] = ("kind", "schema", "seed", "config_hash")

#: Per-frame datasets of a chunk file and their dtypes (``image`` is uint8 ``(N, 3, H, W)``).
FRAME_DATASETS: dict[str, str] = {
    "image": "uint8", "state": "float32", "control": "float32", "action": "float32", "valid": "bool",
    "disturbed": "bool", "episode": "int64", "step": "int64",
    "status/success": "bool", "status/return_status": "str", "status/fallback": "uint8",
    "status/iterations": "int32", "status/solve_ms": "float32",
}
#: Per-frame datasets of a chunk of an obstacle dataset (``GenerateConfig.obstacles``): the
#: obstacle slots relative to the car, ``(N, OBSTACLE_SLOTS, 4)`` = ``(s_o - s, d_o - d,
#: half_length, half_width)`` [m] (zeros in an empty slot), and which slots hold one ``(N, K)``.
OBSTACLE_DATASETS: dict[str, str] = {"obstacles": "float32", "obstacle_present": "bool"}
#: Obstacle slots per frame: the nearest obstacles not yet passed (:func:`attclf.sim.obstacles.obstacle_slots`),
#: as many as the suite's roads have (``ObstacleConfig().count``).
OBSTACLE_SLOTS = 2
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
    atomic.write_json(path, obj, sort_keys=True, allow_nan=False)


# ----------------------------------------------------------------------------- identity

def config_hash(config: Mapping[str, Any]) -> str:
    """A short stable hash of a JSON-able config (tuples and lists hash alike)."""
    blob = json.dumps(json.loads(json.dumps(dict(config))), sort_keys=True, allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_identity(kind: str, config: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """The identity of a dataset run (see :data:`IDENTITY_FIELDS`); ``config`` holds only the
    fields that change the data (the caller leaves out workers, paths, progress)."""
    return {"kind": kind, "schema": FORMAT_VERSION, "config_hash": config_hash(config), "seed": int(seed)}


def stamp_identity(attrs: MutableMapping[str, Any], identity: Mapping[str, Any], chunk: int | None = None) -> None:
    """Store ``identity`` (and the chunk index) as ``identity/<field>`` attributes of a file."""
    for key in IDENTITY_FIELDS:
        attrs[f"identity/{key}"] = identity[key]
    if chunk is not None:
        attrs["identity/chunk"] = int(chunk)


def check_identity(path: Path, attrs: Mapping[str, Any], expected: Mapping[str, Any], chunk: int | None = None) -> None:
    """:class:`DatasetError` naming ``path`` and the field unless the file's identity
    attributes equal ``expected`` (and its chunk index ``chunk``): a chunk of another dataset
    (another seed, config or schema), or one with a missing or malformed identity, is refused
    before it is reused."""
    want: dict[str, Any] = {k: expected[k] for k in IDENTITY_FIELDS}
    if chunk is not None:
        want["chunk"] = int(chunk)
    for key, value in want.items():
        name = f"identity/{key}"
        if name not in attrs:
            raise DatasetError(f"{path}: no {name} attribute; not a chunk of this dataset (or of another format)")
        got = attrs[name]
        got = got.item() if isinstance(got, np.generic) else got
        got = got.decode() if isinstance(got, bytes) else got
        if type(got) is not type(value) or got != value:
            raise DatasetError(f"{path}: {name} is {got!r}, this dataset's is {value!r}: the file belongs to "
                               f"another run; remove it or use that run's settings")


def check_manifest_identity(path: Path, manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest's ``identity``, checked for its fields and types; ``DatasetError`` naming
    the file and the field otherwise."""
    ident = manifest.get("identity")
    if not isinstance(ident, dict):
        raise DatasetError(f"{path}: no identity in the manifest")
    types = {"kind": str, "schema": int, "config_hash": str, "seed": int}
    for key, tp in types.items():
        if type(ident.get(key)) is not tp:
            raise DatasetError(f"{path}: identity.{key} is {ident.get(key)!r}, expected a {tp.__name__}")
    if ident["schema"] != FORMAT_VERSION:
        raise DatasetError(f"{path}: identity.schema {ident['schema']!r}, this reader knows {FORMAT_VERSION}")
    return ident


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
        extra = [k for k in OBSTACLE_DATASETS if k in f]
        if extra and len(extra) != len(OBSTACLE_DATASETS):
            raise DatasetError(f"{path}: obstacle datasets {extra} without {sorted(set(OBSTACLE_DATASETS) - set(extra))}")
        bad = [k for k in (*FRAME_DATASETS, *extra) if f[k].shape[0] != n]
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
