"""``attclf export``: a trained policy as an ONNX graph and a torch.export program, verified.

    attclf export runs/demo/train/att_clf_image/best.pt --output exported/att_clf_image

Writes ``policy.onnx``, ``policy.pt2`` and ``export.json`` into the output folder, replays a
closed-loop drive of the PyTorch policy through onnxruntime and the program, and prints the
largest control difference and the step time of each runtime next to the PyTorch policy's,
then the same frames fed B at a time (``--batches``): difference and steps per second.
See docs/export.md.
"""

from __future__ import annotations

import argparse

from attclf.commands._output import OutputError, writable_dir
from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.export import ExportConfig, export_policy

#: Frames the check drive replays at most (``--frames``).
MAX_FRAMES = 10_000


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="attclf export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="policy checkpoint (best.pt or last.pt of `attclf train`)")
    p.add_argument("--output", required=True, metavar="DIR", help="folder for policy.onnx, policy.pt2, export.json")
    add_dataclass_args(p, ExportConfig)
    ns = p.parse_args(argv)
    config = dataclass_from_args(ns, ExportConfig)
    if config.frames > MAX_FRAMES:
        raise OutputError(f"--frames {config.frames}: at most {MAX_FRAMES} frames are replayed (each through four "
                          f"runtimes, about 10 ms a frame); the check needs far fewer")
    output = writable_dir(ns.output)

    import torch

    from attclf.policies.checkpoint import load_net

    net = load_net(ns.checkpoint)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the per-step timings are of a one-thread control loop
    try:
        result = export_policy(net, output, config, source=str(ns.checkpoint))
    finally:
        torch.set_num_threads(threads)
    print(f"{net.kind}: wrote {result.onnx}, {result.program}, {result.report}")
    print(f"{'runtime':<22} {'max |du|':>10} {'ms/step':>9} {'ratio':>7}")
    base = result.checks[0].median_ms
    for c in result.checks:
        print(f"{c.name:<22} {c.max_abs_diff:>10.2e} {c.median_ms:>9.3f} {c.median_ms / base:>7.2f}")
    print(f"{'runtime':<22} {'B':>5} {'max |du|':>10} {'ms/call':>9} {'steps/s':>10}")
    for b in result.batched:
        print(f"{b.name:<22} {b.batch:>5} {b.max_abs_diff:>10.2e} {b.median_ms:>9.3f} {b.steps_per_s:>10.0f}")
    return 0
