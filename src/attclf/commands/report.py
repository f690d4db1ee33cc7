"""``attclf report RUN_DIR [--embed]``: tables, figures and ``report.html`` for a run folder.

The folder must hold a readable ``results.json`` (``attclf reproduce`` or ``attclf evaluate``
write it), or, for a run of the obstacle suite alone, a readable ``results_obstacles.json``;
every other artefact is optional and what is absent is listed in the report.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from attclf.commands._output import writable_dir
from attclf.config import ArgumentParser
from attclf.errors import UserError
from attclf.report import table1_text, write_report
from attclf.report.run_folder import RESULTS, RESULTS_GLARE, RESULTS_OBSTACLES, read_results
from attclf.report.writer import obstacles_text


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="attclf report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="run folder, e.g. runs/demo")
    parser.add_argument("--embed", action="store_true",
                        help="inline the images into report.html (one portable file)")
    args = parser.parse_args(argv)
    if not args.run_dir.is_dir():
        raise UserError(f"run folder {str(args.run_dir)!r} does not exist or is not a folder")
    obstacles_only = (args.run_dir / RESULTS_OBSTACLES).exists() and not (args.run_dir / RESULTS).exists()
    for name in (RESULTS_OBSTACLES,) if obstacles_only else (RESULTS, RESULTS_GLARE, RESULTS_OBSTACLES):
        if name == RESULTS or (args.run_dir / name).exists():
            read_results(args.run_dir / name)
    writable_dir(args.run_dir, "RUN_DIR")
    path = write_report(args.run_dir, embed=args.embed)
    print(obstacles_text(args.run_dir) if obstacles_only else table1_text(args.run_dir))
    print(f"report: {path}")
    return 0
