"""Guided datasets: generation with the NMPC expert (``attclf generate``) and reading.

Public surface: :class:`SequenceDataset`, :class:`GenerateConfig` (+ presets),
:func:`generate`, the state indices ``S, D, MU, V, DELTA, KAPPA`` and ``STATE_FIELDS``.
The sample schema is ``docs/dataset_schema.md``.
"""

from __future__ import annotations

import argparse

from attclf.data.config import PRESETS, DisturbanceConfig, GenerateConfig, demo_preset, paper_preset, tiny_preset
from attclf.data.dataset import SequenceDataset
from attclf.data.schema import (D, DELTA, EVAL_SEED_START, FORMAT_VERSION, KAPPA, MU, S, STATE_FIELDS, V,
                                DatasetError, split_of)

__all__ = ["D", "DELTA", "EVAL_SEED_START", "FORMAT_VERSION", "KAPPA", "MU", "PRESETS", "S", "STATE_FIELDS", "V",
           "DatasetError", "DisturbanceConfig", "GenerateConfig", "SequenceDataset", "demo_preset", "generate",
           "main", "paper_preset", "parse_config", "split_of", "tiny_preset"]


def generate(cfg: GenerateConfig):
    """Generate or resume the dataset of ``cfg``; returns a :class:`~attclf.data.generation.GenerateSummary`."""
    from attclf.data.generation import generate as _generate

    return _generate(cfg)


def parse_config(argv: list[str] | None) -> GenerateConfig:
    """``--preset NAME`` picks the base config; every other flag overrides one field."""
    from attclf.config import add_dataclass_args, dataclass_from_args

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="demo")
    known, _ = pre.parse_known_args(argv)
    parser = argparse.ArgumentParser(prog="attclf generate",
                                     description="Generate an NMPC-labelled guided dataset (paper Sec. 5.1). "
                                                 "Rerunning with the same settings resumes an interrupted run.")
    add_dataclass_args(parser, GenerateConfig)
    ns = parser.parse_args(argv)
    return dataclass_from_args(ns, GenerateConfig, base=PRESETS[known.preset]())


def main(argv: list[str] | None = None) -> int:
    import sys

    try:
        cfg = parse_config(argv)
        summary = generate(cfg)
    except (DatasetError, ValueError) as exc:
        print(f"attclf generate: error: {exc}", file=sys.stderr)
        return 1
    n_new = len(summary.new)
    rate = f"{summary.frames_per_s:.1f} frames/s" if summary.frames else "n/a"
    share = f" ({100 * summary.failures / summary.frames:.2f}%)" if summary.frames else ""
    print(f"attclf generate: {summary.output}: {n_new} new chunk(s) ({sum(r.episodes for r in summary.new)} episodes, "
          f"{summary.frames} frames) in {summary.elapsed_s:.1f} s = {rate} with the NMPC expert inside, "
          f"{cfg.workers} worker(s); NMPC failures {summary.failures}{share} (valid=False); "
          f"{summary.chunks_done_before} chunk(s) were already done")
    print(f"attclf generate: dataset total {summary.total_frames} frames in {cfg.n_chunks} chunks, "
          f"{summary.total_failures} failed labels")
    return 0
