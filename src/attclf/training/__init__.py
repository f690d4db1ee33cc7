"""Imitation training of the learned policies (Sec. 5.2).

:func:`train` opens a config's datasets and fits its policy; :func:`fit` trains on given
datasets. Submodules: ``config`` (:class:`TrainConfig`, presets), ``data``, ``losses``,
``loop``, ``trainee`` (what the QP is fed while training), ``teacher`` (the privileged
att-CLF (state) teacher), ``warmup``, ``batches``, ``runfolder`` (lock, resume checks), ``distributed`` (DDP),
``runlog``, ``curves``, ``synthetic`` (a schema-exact synthetic dataset). Names load
lazily, so ``attclf.training.curves`` does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "TrainConfig": "config", "PRESETS": "config", "demo_preset": "config", "paper_preset": "config",
    "open_datasets": "data", "state_spread": "data",
    "LossConfig": "losses", "imitation_loss": "losses",
    "FitResult": "loop", "fit": "loop", "train": "loop", "evaluate_loss": "loop", "warm_up": "warmup",
    "plot_training_curves": "curves",
    "SyntheticConfig": "synthetic", "SyntheticLaneDataset": "synthetic", "synthetic_splits": "synthetic",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'attclf.training' has no attribute {name!r}")
    return getattr(importlib.import_module(f"attclf.training.{_WHERE[name]}"), name)


def __dir__() -> list[str]:
    return __all__
