"""``attclf report RUN_DIR [--embed]``: tables, figures and ``report.html`` for a run folder.

The folder must hold a readable ``results.json`` (``attclf reproduce`` or ``attclf evaluate``
write it); every other artefact is optional and what is absent is listed in the report.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from attclf.commands._output import writable_dir
from attclf.config import ArgumentParser
from attclf.errors import UserError
from attclf.report import table1_text, write_report
from attclf.report.run_folder import RESULTS, RESULTS_GLARE, read_results


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="attclf report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="run folder, e.g. runs/demo")
    parser.add_argument("--embed", action="store_true",
                        help="inline the images into report.html (one portable file)")
    args = parser.parse_args(argv)
    if not args.run_dir.is_dir():
        raise UserError(f"run folder {str(args.run_dir)!r} does not exist or is not a folder")
    read_results(args.run_dir / RESULTS)
    if (args.run_dir / RESULTS_GLARE).exists():
        read_results(args.run_dir / RESULTS_GLARE)
    writable_dir(args.run_dir, "RUN_DIR")
    path = write_report(args.run_dir, embed=args.embed)
    print(table1_text(args.run_dir))
    print(f"report: {path}")
    return 0
