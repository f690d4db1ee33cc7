"""A dataset folder as both dataset kinds (expert data, perception frames) open it for writing.

:func:`dataset_folder` checks the output path, takes the folder's lock (one writer at a time),
checks the manifest against the config (or writes it), drops the temporary files of a killed
run and checks the identity of every chunk already there; what is left to write is the
caller's. :func:`dataset_identity` is what every chunk of a config's dataset is stamped with.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from attclf.atomic import stale_temps
from attclf.data.config import RESUME_MAY_CHANGE, RUN_ONLY
from attclf.data.schema import (
    CHUNK_GLOB,
    FORMAT_VERSION,
    MANIFEST,
    DatasetError,
    check_identity,
    check_manifest_identity,
    chunk_name,
    open_chunk,
    read_manifest,
    run_identity,
    write_json_atomic,
)

__all__ = ["KIND", "dataset_folder", "dataset_identity"]

#: The dataset kind of the expert data (perception frames name their own, ``cfg.kind``).
KIND = "guided"


def dataset_identity(cfg: Any) -> dict[str, Any]:
    """The identity every chunk of ``cfg``'s dataset carries (:func:`attclf.data.schema.run_identity`)."""
    return run_identity(getattr(cfg, "kind", KIND), _comparable(stored_config(cfg)), cfg.seed)


def stored_config(cfg: Any) -> dict[str, Any]:
    """``cfg`` as the manifest stores it: tuples as lists, without how the run is executed (and
    without ``obstacles`` when off and ``p_unmarked`` when 0, so such a dataset hashes as a config
    that lacks the field does)."""
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_ONLY}
    if config.get("obstacles") is False:
        del config["obstacles"]
    if config.get("p_unmarked") == 0.0:
        del config["p_unmarked"]
    return json.loads(json.dumps(config))


def _comparable(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in RESUME_MAY_CHANGE}


def _check_or_write_manifest(cfg: Any, out: Path) -> None:
    mine = stored_config(cfg)
    if (out / MANIFEST).exists():
        manifest = read_manifest(out)
        check_manifest_identity(out / MANIFEST, manifest)
        theirs = manifest["config"]
        diff = sorted(k for k in set(_comparable(mine)) | set(_comparable(theirs)) if mine.get(k) != theirs.get(k))
        if diff:
            raise DatasetError(f"{out / MANIFEST}: the folder holds a dataset made with another config (fields "
                               f"{diff} differ); choose another --output or the same settings to resume")
        return
    write_json_atomic(out / MANIFEST, {"format_version": FORMAT_VERSION, "config": mine, "n_chunks": cfg.n_chunks,
                                       "episodes": cfg.episodes, "chunk_glob": CHUNK_GLOB,
                                       "identity": dataset_identity(cfg)})


@contextmanager
def dataset_folder(cfg: Any) -> Iterator[tuple[Path, list[int]]]:
    """Open ``cfg.output`` for writing ``cfg``'s chunks: yields ``(folder, chunks already done)``
    with the folder locked until the block ends.

    ``cfg`` is a :class:`~attclf.data.config.GenerateConfig` or a
    :class:`~attclf.data.config.PerceptionDataConfig` (the fields both have: ``output``,
    ``seed``, ``n_chunks``, ``episodes``).

    Raises:
        DatasetError: the output is a file or not writable, another writer holds the folder,
            the manifest is another config's, or a chunk there is unreadable or foreign.
    """
    out = Path(cfg.output)
    existing = next((p for p in (out, *out.parents) if p.exists()), Path("."))
    if not existing.is_dir():
        raise DatasetError(f"--output {cfg.output!r}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise DatasetError(f"--output {cfg.output!r}: {existing} is not writable")
    out.mkdir(parents=True, exist_ok=True)
    lock = open(out / ".lock", "w")  # noqa: SIM115 - the flock lives as long as this handle, closed in `finally`
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        lock.close()
        raise DatasetError(f"{out}: another `attclf generate` is writing this folder") from exc
    try:
        _check_or_write_manifest(cfg, out)
        for stale in stale_temps(out):
            stale.unlink()  # a chunk of a killed run: redone from scratch
        done = []
        identity = dataset_identity(cfg)
        for c in range(cfg.n_chunks):
            path = out / chunk_name(c)
            if path.exists():
                # A complete-named but unreadable or foreign file is an error, not redone or reused silently.
                with open_chunk(path) as f:
                    check_identity(path, f.attrs, identity, c)
                done.append(c)
        yield out, done
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
