"""Run logs: ``metrics.jsonl`` (one JSON object per logged step and per epoch), ``history.csv``,
and TensorBoard event files when the ``tensorboard`` package is installed (not a dependency)."""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path

from attclf.atomic import atomic_path


class RunLogger:
    """``metrics.jsonl`` always; TensorBoard scalars as well when ``tensorboard`` imports."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "metrics.jsonl"
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(folder / "tb"))
        except ImportError:
            pass

    def log(self, kind: str, step: int, values: Mapping[str, float | str]) -> None:
        """Append one JSON line; numbers also go to TensorBoard when it is installed."""
        with self.path.open("a") as f:
            f.write(json.dumps({"kind": kind, "step": step, **values}) + "\n")
        if self.writer is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)):
                    self.writer.add_scalar(f"{kind}/{k}", v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def write_history(path: Path, history: list[dict]) -> None:
    keys = sorted({k for rec in history for k in rec})
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)

