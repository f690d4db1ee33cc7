"""``attclf drive``: one closed-loop drive of a controller in one scene, saved as a video.

    attclf drive --controller clf --seed 1000000 --output drive.gif
    attclf drive --controller att-clf-image --checkpoint runs/demo/train/att_clf_image/best.pt --scenario sun-glare
"""

from __future__ import annotations

import argparse

from attclf.commands._output import writable_file
from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.evaluation import parse_controllers
from attclf.experiments.drive import DriveConfig, drive
from attclf.methods import CONTROLLER_NAMES


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="attclf drive", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", required=True, metavar="NAME",
                   help=f"{', '.join(CONTROLLER_NAMES)} (NAME+up: uncertainty propagation; NAME+oracle: true state "
                        "into the QP; NAME+perception: a perception stage's estimates into the state policy)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="PATH", help="checkpoint of a learned controller")
    p.add_argument("--perception", default=None, metavar="PATH",
                   help="perception.pt of a perception stage (NAME+perception: its estimates into the state policy)")
    add_dataclass_args(p, DriveConfig)
    ns = p.parse_args(argv)
    cfg = dataclass_from_args(ns, DriveConfig)
    spec = parse_controllers([ns.controller], ns.checkpoint, cfg.uncertainty, perception=ns.perception)[0]
    writable_file(cfg.output)
    out = drive(spec, cfg.seed, cfg.scenario, cfg.steps, cfg.output, cfg.scale, cfg.frame_stride)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0
