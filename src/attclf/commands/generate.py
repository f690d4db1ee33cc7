"""``attclf generate``: an NMPC-labelled guided dataset (paper Sec. 5.1); see docs/dataset_schema.md.

    attclf generate --preset demo --output data/demo --workers 2
    attclf generate --preset paper --backend ray --address auto

``--preset NAME`` picks the base config, every other flag overrides one field of
:class:`attclf.data.GenerateConfig`; rerunning with the same settings resumes.
"""

from __future__ import annotations

import sys

from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.data.config import PRESETS, GenerateConfig
from attclf.errors import UserError

__all__ = ["main", "parse_config"]


def parse_config(argv: list[str] | None) -> GenerateConfig:
    """``--preset NAME`` picks the base config; every other flag overrides one field."""
    pre = ArgumentParser(prog="attclf generate", add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="demo")
    known, _ = pre.parse_known_args(argv)
    parser = ArgumentParser(prog="attclf generate",
                                     description="Generate an NMPC-labelled guided dataset (paper Sec. 5.1). "
                                                 "Rerunning with the same settings resumes an interrupted run.")
    add_dataclass_args(parser, GenerateConfig)
    ns = parser.parse_args(argv)
    return dataclass_from_args(ns, GenerateConfig, base=PRESETS[known.preset]())


def main(argv: list[str] | None = None) -> int:
    from attclf.data.generation import generate

    try:
        cfg = parse_config(argv)
        summary = generate(cfg)
    except (UserError, ValueError) as exc:
        print(f"attclf generate: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nattclf generate: interrupted; finished chunks are kept; rerun the same command to resume",
              file=sys.stderr)
        return 130
    n_new = len(summary.new)
    rate = f"{summary.frames_per_s:.1f} frames/s" if summary.frames else "n/a"
    share = f" ({100 * summary.failures / summary.frames:.2f}%)" if summary.frames else ""
    print(f"attclf generate: {summary.output}: {n_new} new chunk(s) ({sum(r.episodes for r in summary.new)} episodes, "
          f"{summary.frames} frames) in {summary.elapsed_s:.1f} s = {rate} with the NMPC expert inside, "
          f"{cfg.workers} worker(s) ({cfg.backend}); NMPC failures {summary.failures}{share} (valid=False); "
          f"{summary.chunks_done_before} chunk(s) were already done")
    print(f"attclf generate: dataset total {summary.total_frames} frames in {cfg.n_chunks} chunks, "
          f"{summary.total_failures} failed labels")
    return 0


if __name__ == "__main__":
    sys.exit(main())
