"""``attclf train``: train a policy by imitation of the expert (Sec. 5.2).

``--preset NAME`` picks the base :class:`~attclf.training.TrainConfig`; every other flag
overrides one of its fields. ``torchrun --nproc-per-node N -m attclf.cli train ...`` trains
with DDP on N processes (:mod:`attclf.training.distributed`).
"""

from __future__ import annotations

import json
import os

from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.training import PRESETS, TrainConfig, fit, open_datasets
from attclf.training.config import TrainConfigError


def parse_config(argv: list[str] | None) -> TrainConfig:
    """``--preset NAME`` picks the base config; every other flag overrides one field."""
    pre = ArgumentParser(prog="attclf train", add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="demo",
                     help="base configuration the other flags override (default: demo)")
    known, _ = pre.parse_known_args(argv)
    parser = ArgumentParser(prog="attclf train", parents=[pre],
                                     description="Train a policy by imitation of the expert (Sec. 5.2).")
    parser.add_argument("--force-threads", action="store_true",
                        help="allow --threads above this machine's CPU count (oversubscribed)")
    add_dataclass_args(parser, TrainConfig)
    ns = parser.parse_args(argv)
    cfg = dataclass_from_args(ns, TrainConfig, base=PRESETS[known.preset]())
    cpus = os.cpu_count() or 1
    if cfg.threads > cpus and not ns.force_threads:
        raise TrainConfigError(f"--threads {cfg.threads} is more than the {cpus} CPUs here; oversubscribed threads "
                               f"only slow training down (--force-threads to insist)")
    return cfg


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(argv)
    train_set, val_set = open_datasets(cfg)
    result = fit(cfg, train_set, val_set)
    if result.rank != 0:  # under torchrun, rank 0 writes the run folder and reports
        return 0
    if cfg.policy.kind in ("att_clf_image", "att_clf_state"):
        from attclf.policies.attention import attention_profile, plot_attention_profile

        net = result.net.to("cpu")
        best = result.output / "best.pt"
        if best.exists():
            from attclf.policies.checkpoint import load_net

            net = load_net(best)
        plot_attention_profile(attention_profile(net, val_set), result.output / "attention_profile.png")
    last = result.history[-1] if result.history else {}
    print(json.dumps({"output": str(result.output), "best_val": result.best_val,
                      "epochs": len(result.history), "last": last}, indent=2))
    return 0
