"""Exported policies against the PyTorch policy: control difference, time per control step,
and steps per second per batch size.

    python benchmarks/bench_export.py                       # randomly initialised demo-size policies
    python benchmarks/bench_export.py --kinds att_clf_state att_clf_image
    python benchmarks/bench_export.py CKPT [CKPT ...]       # trained checkpoints
    python benchmarks/bench_export.py --frames 200 --seed 2000000 --batches 1 8 64

For each policy: ``attclf.export.export_policy`` (ONNX + torch.export, replayed over a
closed-loop drive of the PyTorch policy), then two tables, all measured side by side in one
run on one thread:

* one car, frame by frame: per runtime the largest ``|u - u_pytorch|`` over the frames, the
  median step time and its ratio to the PyTorch policy's step
  (:meth:`attclf.policies.LearnedPolicy.act`);
* the frames fed ``B`` at a time (each with its recorded LSTM memory): per batch size the
  steps per second of the PyTorch policy's batched forward, of onnxruntime and of the ``.pt2``
  program, the largest ``|u - u_pytorch|`` of each, and onnxruntime's speed-up over PyTorch.
"""

from __future__ import annotations

import argparse
import tempfile
import warnings

import torch

from attclf.export import ExportConfig, export_policy
from attclf.policies import POLICY_KINDS, PolicyConfig, build_policy
from attclf.policies.checkpoint import load_net


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="*", help="policy checkpoints (default: one random policy per kind)")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--seed", type=int, default=ExportConfig().seed)
    p.add_argument("--batches", type=int, nargs="+", default=list(ExportConfig().batches))
    p.add_argument("--kinds", nargs="+", choices=POLICY_KINDS, default=list(POLICY_KINDS),
                   help="policy kinds to build at random (without checkpoints)")
    ns = p.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    if ns.checkpoints:
        nets = [(path, load_net(path)) for path in ns.checkpoints]
    else:
        torch.manual_seed(0)
        nets = [(f"random {kind}", build_policy(PolicyConfig(kind=kind)).eval()) for kind in ns.kinds]
    config = ExportConfig(frames=ns.frames, seed=ns.seed, batches=tuple(ns.batches))
    results = []
    for _, net in nets:
        with tempfile.TemporaryDirectory() as out:
            results.append((net.kind, export_policy(net, out, config)))
    print(f"{'policy':<16} {'runtime':<22} {'max |du|':>10} {'ms/step':>9} {'ratio':>7}")
    for kind, result in results:
        base = result.checks[0].median_ms
        for c in result.checks:
            print(f"{kind:<16} {c.name:<22} {c.max_abs_diff:>10.2e} {c.median_ms:>9.3f} {c.median_ms / base:>7.2f}")
    print(f"({len(nets)} policies, {ns.frames} frames each, seed {ns.seed}; ratio = time / PyTorch policy's time)\n")
    print(f"{'policy':<16} {'B':>4} {'pytorch st/s':>13} {'onnxrt st/s':>12} {'.pt2 st/s':>10} {'ort/pytorch':>12} "
          f"{'max |du| ort':>13} {'max |du| pt2':>13}")
    for kind, result in results:
        by = {(c.name, c.batch): c for c in result.batched}
        for b in config.batches:
            pt, ort, pt2 = by["pytorch policy", b], by["onnxruntime", b], by["torch.export (.pt2)", b]
            print(f"{kind:<16} {b:>4} {pt.steps_per_s:>13.0f} {ort.steps_per_s:>12.0f} {pt2.steps_per_s:>10.0f} "
                  f"{ort.steps_per_s / pt.steps_per_s:>12.1f} {ort.max_abs_diff:>13.2e} {pt2.max_abs_diff:>13.2e}")
    print("(steps/s = B / median wall time of one call of B frames; one thread)")


if __name__ == "__main__":
    main()
