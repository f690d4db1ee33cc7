"""``attclf reproduce``: data, training, evaluation and the report in one resumable run.

Stages: data, training of the learned policies (every seed), evaluation under normal and sun-glare
scenes, figures, report; each recorded in ``<output>/stages.json`` when it finishes, so rerunning
the same command resumes (with another --workers, --backend or --address, or from the folder
under another name, too).
"""

from __future__ import annotations

import argparse

from attclf.commands._output import writable_dir
from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.experiments.config import ReproduceConfig
from attclf.experiments.plan import make_plan
from attclf.experiments.reproduce import reproduce


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="attclf reproduce", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(parser, ReproduceConfig)
    cfg = dataclass_from_args(parser.parse_args(argv), ReproduceConfig)
    make_plan(cfg)
    writable_dir(cfg.run_dir)
    reproduce(cfg)
    return 0
