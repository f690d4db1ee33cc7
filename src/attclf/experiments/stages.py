"""The resumable record of a reproduction run: ``<run folder>/stages.json``.

It holds the run's config and, per finished stage, its duration, a summary and the machine it
ran on. A rerun into the same folder skips finished stages; it must have the same config up to
the fields in :data:`~attclf.experiments.config.RESUME_MAY_CHANGE` (the folder's spelling or
place, the worker count), and a differing field is named in the error.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from attclf import atomic
from attclf.errors import UserError
from attclf.experiments.config import BEFORE_FIELD, RESUME_MAY_CHANGE, ReproduceConfig

STAGES_JSON = "stages.json"


class RunFolderMismatchError(UserError):
    """The run folder holds a run with another config, or a corrupt record."""


def machine_record(workers: int) -> dict[str, Any]:
    """Where a stage ran: platform, CPU, logical CPU count, torch threads, workers."""
    return {"system": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor() or None, "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "workers": workers, "torch": torch.__version__}


def _comparable(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in RESUME_MAY_CHANGE}


def config_difference(mine: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """``field: <here> here, <there> in the run folder`` for each field that blocks a resume."""
    a, b = _comparable(mine), _comparable(theirs)
    return [f"{k}: {a.get(k)!r} here, {b.get(k)!r} in the run folder" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)]


class Stages:
    """Which stages of a run folder are finished, persisted in ``stages.json``.

    The record is written (atomically) when the object is made and after every finished stage;
    the caller validates the config and holds the folder's lock first.
    """

    def __init__(self, run_dir: Path, config: ReproduceConfig) -> None:
        self.path = Path(run_dir) / STAGES_JSON
        self.config = config
        mine = asdict(config)
        if self.path.exists():
            try:
                state = json.loads(self.path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise RunFolderMismatchError(f"{self.path} is corrupted ({exc}); delete it to rerun every stage") \
                    from exc
            if not isinstance(state, dict) or not isinstance(state.get("config"), dict) \
                    or not isinstance(state.get("done"), dict):
                raise RunFolderMismatchError(f"{self.path} is not a stages record; delete it to rerun every stage")
            # a record from before a field existed did what BEFORE_FIELD says, else the default
            defaults = {f.name: BEFORE_FIELD.get(f.name, f.default) for f in fields(ReproduceConfig)}
            diff = config_difference(mine, {**defaults, **state["config"]})
            if diff:
                raise RunFolderMismatchError(f"{self.path.parent} holds a run with another config ({'; '.join(diff)}); "
                                             "use another --output, or the same settings to resume")
            state["config"] = mine
        else:
            state = {"config": mine, "done": {}}
        self.state = state
        self._write()

    def done(self, name: str) -> bool:
        return name in self.state["done"]

    def record(self, name: str) -> dict[str, Any] | None:
        """What stage ``name`` recorded when it finished, or None."""
        return self.state["done"].get(name)

    def _write(self) -> None:
        atomic.write_json(self.path, self.state)

    def finish(self, name: str, seconds: float, info: dict) -> None:
        """Record stage ``name`` as finished after ``seconds``, with its summary ``info``."""
        self.state["done"][name] = {"seconds": round(seconds, 1), **info,
                                    "machine": machine_record(self.config.workers)}
        self._write()

    def run(self, name: str, fn: Callable[[], dict | None]) -> None:
        if self.done(name):
            print(f"[reproduce] {name}: done earlier, skipped")
            return
        print(f"[reproduce] {name} ...", flush=True)
        t0 = time.perf_counter()
        info = fn() or {}
        self.finish(name, time.perf_counter() - t0, info)
        print(f"[reproduce] {name}: {self.state['done'][name]['seconds']} s", flush=True)
