"""Exported policies against the PyTorch policy: control difference and time per control step.

    python benchmarks/bench_export.py                       # randomly initialised demo-size policies
    python benchmarks/bench_export.py CKPT [CKPT ...]       # trained checkpoints
    python benchmarks/bench_export.py --frames 200 --seed 2000000

For each policy: ``attclf.export.export_policy`` (ONNX + torch.export, replayed over a
closed-loop drive of the PyTorch policy), then one row per runtime: the largest
``|u - u_pytorch|`` over the frames, the median step time and its ratio to the PyTorch
policy's step (:meth:`attclf.policies.LearnedPolicy.act`), all measured side by side in one
run on one thread.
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
    ns = p.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    if ns.checkpoints:
        nets = [(path, load_net(path)) for path in ns.checkpoints]
    else:
        torch.manual_seed(0)
        nets = [(f"random {kind}", build_policy(PolicyConfig(kind=kind)).eval()) for kind in POLICY_KINDS]
    config = ExportConfig(frames=ns.frames, seed=ns.seed)
    print(f"{'policy':<16} {'runtime':<22} {'max |du|':>10} {'ms/step':>9} {'ratio':>7}")
    for _name, net in nets:
        with tempfile.TemporaryDirectory() as out:
            checks = export_policy(net, out, config).checks
        base = checks[0].median_ms
        for c in checks:
            print(f"{net.kind:<16} {c.name:<22} {c.max_abs_diff:>10.2e} {c.median_ms:>9.3f} {c.median_ms / base:>7.2f}")
    print(f"({len(nets)} policies, {ns.frames} frames each, seed {ns.seed}; ratio = time / PyTorch policy's time)")


if __name__ == "__main__":
    main()
