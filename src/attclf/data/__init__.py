"""Guided datasets: generation with the NMPC expert (``attclf generate``) and reading.

Public surface: :class:`SequenceDataset`, :class:`GenerateConfig` (+ presets),
:func:`generate`, the dataset-state indices ``S, D, MU, V, DELTA, KAPPA`` (from :mod:`attclf.state`) and ``STATE_FIELDS``.
The sample schema is ``docs/dataset_schema.md``.
"""

from __future__ import annotations

from attclf.data.config import (
    PRESETS,
    DisturbanceConfig,
    GenerateConfig,
    demo_preset,
    paper_preset,
    tiny_preset,
)
from attclf.data.dataset import SequenceDataset
from attclf.data.schema import EVAL_SEED_START, FORMAT_VERSION, STATE_FIELDS, DatasetError, split_of
from attclf.state import DELTA, KAPPA, MU, D, S, V

__all__ = [
    "DELTA",
    "EVAL_SEED_START",
    "FORMAT_VERSION",
    "KAPPA",
    "MU",
    "PRESETS",
    "STATE_FIELDS",
    "D",
    "DatasetError",
    "DisturbanceConfig",
    "GenerateConfig",
    "S",
    "SequenceDataset",
    "V",
    "demo_preset",
    "generate",
    "paper_preset",
    "split_of",
    "tiny_preset",
]


def generate(cfg: GenerateConfig):
    """Generate or resume the dataset of ``cfg``; returns a :class:`~attclf.data.generation.GenerateSummary`."""
    from attclf.data.generation import generate as _generate

    return _generate(cfg)
