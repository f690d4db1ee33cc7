"""``attclf generate``: an NMPC-labelled guided dataset (paper Sec. 5.1); see docs/dataset_schema.md.

    attclf generate --preset demo --output data/demo --workers 2
    attclf generate --preset paper --backend ray --address auto
    attclf generate --kind perception --preset demo --output data/demo-perception

``--kind perception`` renders perception frames without the expert
(:class:`attclf.data.config.PerceptionDataConfig`) instead of the NMPC-labelled data.

``--preset NAME`` picks the base config, every other flag overrides one field of
:class:`attclf.data.GenerateConfig`; rerunning with the same settings resumes.
"""

from __future__ import annotations

import sys

from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.data.config import PERCEPTION_PRESETS, PRESETS, GenerateConfig, PerceptionDataConfig
from attclf.errors import UserError

__all__ = ["main", "parse_config"]


def parse_config(argv: list[str] | None) -> GenerateConfig | PerceptionDataConfig:
    """``--kind`` picks the dataset kind, ``--preset NAME`` the base config; every other flag
    overrides one field."""
    pre = ArgumentParser(prog="attclf generate", add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="demo")
    pre.add_argument("--kind", choices=("expert", "perception"), default="expert")
    known, _ = pre.parse_known_args(argv)
    if known.kind == "perception":
        parser = ArgumentParser(prog="attclf generate --kind perception",
                                description="Render perception frames without the expert.")
        add_dataclass_args(parser, PerceptionDataConfig)  # its ``kind`` field gives the --kind flag
        ns = parser.parse_args(argv)
        return dataclass_from_args(ns, PerceptionDataConfig, base=PERCEPTION_PRESETS[known.preset]())
    parser = ArgumentParser(prog="attclf generate",
                                     description="Generate an NMPC-labelled guided dataset (paper Sec. 5.1). "
                                                 "Rerunning with the same settings resumes an interrupted run.")
    parser.add_argument("--kind", choices=("expert", "perception"), default="expert",
                        help="expert: NMPC-labelled driving data; perception: frames rendered without the expert")
    add_dataclass_args(parser, GenerateConfig)
    ns = parser.parse_args(argv)
    del ns.kind
    return dataclass_from_args(ns, GenerateConfig, base=PRESETS[known.preset]())


def main(argv: list[str] | None = None) -> int:
    from attclf.data.generation import generate

    try:
        cfg = parse_config(argv)
        if isinstance(cfg, PerceptionDataConfig):
            return _perception(cfg)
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


def _perception(cfg: PerceptionDataConfig) -> int:
    from attclf.data.perception import generate_perception

    s = generate_perception(cfg)
    rate = f"{s.frames_per_s:.0f} frames/s" if s.frames else "n/a"
    print(f"attclf generate: {s.output}: {s.chunks_new} new perception chunk(s), {s.frames} frames in "
          f"{s.elapsed_s:.1f} s = {rate}, {cfg.workers} worker(s); {s.chunks_done_before} chunk(s) were already "
          f"done; dataset total {s.total_frames} frames in {cfg.n_chunks} chunks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
