"""Cost of the att-CLF QP layer (attclf.clf.AttCLFQP) against the QP solve inside it.

For batch sizes B = 1 (a control step), 50 (uncertainty samples) and 1024 (a training batch)
and both solver paths: median wall time [ms] of the layer's forward under ``no_grad``, of
forward + backward, and of ``solve_qp`` alone on the layer's matrices; the ratio column is
layer forward / solve alone (what the CLF terms, the builder and the checks add). One thread,
float64, the variants alternating over ROUNDS rounds.

    python benchmarks/bench_clf.py
"""

from __future__ import annotations

import statistics
import time

import torch

from attclf.clf import AttCLFQP, AttCLFQPConfig, CLFQPConfig, clf_qp_problem, lane_keeping_clf
from attclf.qp import solve_qp

ROUNDS, REPS = 5, 20


def frames(n: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(n)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack((u(0, 100), u(-1.5, 1.5), u(-0.3, 0.3), u(4, 12), u(-0.4, 0.4)), -1)
    attention = torch.stack((u(0.2, 1.5), u(0.05, 0.3), u(0.1, 0.9)), -1)
    return x, u(-0.05, 0.05), attention, torch.stack((u(-1, 1), u(-0.3, 0.3)), -1)


def median_ms(fn) -> float:
    fn()
    ts = []
    for _ in range(REPS):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def main() -> None:
    torch.set_num_threads(1)
    c = CLFQPConfig()
    print(f"att-CLF QP layer, float64, 1 thread, median of {REPS} calls x {ROUNDS} rounds [ms]")
    print(f"{'B':>5} {'path':>7} {'forward':>9} {'fwd+bwd':>9} {'solve':>9} {'fwd/solve':>10}")
    for B in (1, 50, 1024):
        args = frames(B)
        k1, k2, c1 = args[2].unbind(-1)
        P = clf_qp_problem(lane_keeping_clf(args[0], args[1], k1, k2, c1), args[3], c.eps, H=(c.H_a, c.H_omega),
                           slack_weight=c.slack_weight)
        for path in ("kernel", "tensor"):
            layer = AttCLFQP(AttCLFQPConfig(qp_path=path))
            grad_args = tuple(a.clone().requires_grad_() for a in args)

            # defaults bind this iteration's layer, inputs and path into each timed closure
            def forward(layer=layer, args=args):
                with torch.no_grad():
                    layer(*args)

            def backward(layer=layer, grad_args=grad_args):
                u, _ = layer(*grad_args)
                u.sum().backward()

            def solve(P=P, path=path):
                with torch.no_grad():
                    solve_qp(*P, path=path)

            res = {"forward": [], "backward": [], "solve": []}
            for _ in range(ROUNDS):
                for name, fn in (("forward", forward), ("backward", backward), ("solve", solve)):
                    res[name].append(median_ms(fn))
            f, b, s = (statistics.median(res[k]) for k in ("forward", "backward", "solve"))
            print(f"{B:>5} {path:>7} {f:9.3f} {b:9.3f} {s:9.3f} {f / s:10.2f}")


if __name__ == "__main__":
    main()
