"""One chunk file of a guided dataset, written atomically with the dataset's identity (the
format of :mod:`attclf.data.schema`; the frames come from :mod:`attclf.data.generation` or
:mod:`attclf.data.perception`)."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from attclf.atomic import write_bytes
from attclf.data.config import GenerateConfig, PerceptionDataConfig
from attclf.data.folder import dataset_identity, stored_config
from attclf.data.schema import FALLBACKS, FORMAT_VERSION, stamp_identity

__all__ = ["ChunkResult", "jsonable", "write_chunk"]


@dataclass
class ChunkResult:
    """What one chunk produced (also stored in its file's attributes).

    Attributes:
        chunk: chunk index.
        episodes: episodes in it.
        frames: frames in it.
        failures: frames whose label did not converge (``valid = False``).
        terminated: episodes that ended early because the car left the road.
        elapsed_s: wall time of the rollout and the write [s].
    """

    chunk: int
    episodes: int
    frames: int
    failures: int
    terminated: int
    elapsed_s: float


def jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"cannot store {type(v).__name__} in the scene record")


def write_chunk(path: Path, arrays: dict[str, Any], cfg: GenerateConfig | PerceptionDataConfig, chunk: int, elapsed_s: float) -> ChunkResult:
    """Write one chunk atomically (:func:`attclf.atomic.atomic_path`: a per-process temporary
    file, flushed, fsynced, renamed), stamped with the dataset's identity."""
    n = int(arrays["state"].shape[0])
    comp: dict[str, Any] = {"compression": cfg.compression}
    if cfg.compression == "gzip":
        comp["compression_opts"] = cfg.compression_level
    str_dt = h5py.string_dtype()
    failures = int(n - arrays["valid"].sum())
    terminated = int(arrays["episodes/terminated"].sum())
    # Built in memory and written by Python: HDF5's own writer can crash
    # the process on a full disk; this way a full disk is one error and nothing is left behind.
    # The temporary name is per process, so an orphaned worker of a killed run never writes
    # into the file the resumed run is writing.
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        for key, value in arrays.items():
            if key in ("status/return_status", "episodes/scene"):
                f.create_dataset(key, data=np.array(value, dtype=object), dtype=str_dt)
            elif key == "image":
                # fletcher32 checksums every chunk: a flipped byte is an error, not a wrong pixel.
                f.create_dataset(key, data=value, chunks=(min(cfg.image_chunk, n), *value.shape[1:]),
                                 fletcher32=True, **comp)
            else:
                f.create_dataset(key, data=value, fletcher32=True, compression="gzip", compression_opts=4)
        f.attrs.update({"format_version": FORMAT_VERSION, "chunk": chunk, "n_frames": n,
                        "n_episodes": len(arrays["episodes/id"]), "failures": failures, "terminated": terminated,
                        "state_fields": json.dumps(["s", "d", "mu", "v", "delta", "kappa"]),
                        "fallbacks": json.dumps(list(FALLBACKS)), "elapsed_s": elapsed_s,
                        "config": json.dumps(stored_config(cfg), sort_keys=True)})
        stamp_identity(f.attrs, dataset_identity(cfg), chunk)
        # Written last: a reader that finds it knows every dataset above is whole.
        f.attrs["complete"] = True
    write_bytes(path, buffer.getvalue())
    return ChunkResult(chunk, len(arrays["episodes/id"]), n, failures, terminated, elapsed_s)
