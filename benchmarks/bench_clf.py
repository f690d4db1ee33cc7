"""Cost of the att-CLF QP layer (attclf.clf.AttCLFQP): its general (batched) path against its
one-frame float path, at a control step and inside the layer.

Control steps, one frame at a time over ``FRAMES`` random states (one thread, float64):

* CLF-QP: :class:`attclf.control.CLFQPController`; general = the batched ``control`` on a
  batch of one (the layer's forward), fast = ``act`` (:meth:`AttCLFQP.solve_one`).
* att-CLF (state): a randomly initialised demo-size network; general = ``net.heads`` and
  ``net.control`` under ``inference_mode`` (the forward), fast =
  :meth:`attclf.policies.LearnedPolicy.act` (the same heads, then ``net.control_one``).

Each row: median wall time per step [ms] of both, their ratio, and the largest difference of
the controls between the two paths. The variants alternate over ROUNDS rounds; the median of
the rounds' medians is printed.

Then, as before, the layer alone for B = 1, 50, 1024 and both solver paths: its forward under
``no_grad``, forward + backward, and ``solve_qp`` alone on the layer's matrices.

    python benchmarks/bench_clf.py
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from attclf.clf import AttCLFQP, AttCLFQPConfig, CLFQPConfig, clf_qp_problem, lane_keeping_clf
from attclf.control.base import Observation
from attclf.control.clf_qp import CLFQPController
from attclf.policies import LearnedPolicy, PolicyConfig, build_policy
from attclf.qp import solve_qp

ROUNDS, REPS, FRAMES = 5, 20, 200


def frames(n: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(n)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack((u(0, 100), u(-1.5, 1.5), u(-0.3, 0.3), u(4, 12), u(-0.4, 0.4)), -1)
    attention = torch.stack((u(0.2, 1.5), u(0.05, 0.3), u(0.1, 0.9)), -1)
    return x, u(-0.05, 0.05), attention, torch.stack((u(-1, 1), u(-0.3, 0.3)), -1)


def observations(n: int) -> list[Observation]:
    x, kappa, _, _ = frames(n)
    return [Observation(state=x[i].numpy(), kappa=float(kappa[i])) for i in range(n)]


def median_ms(fn: Callable[[], object]) -> float:
    fn()
    ts = []
    for _ in range(REPS):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def per_step_ms(step: Callable[[Observation], np.ndarray], obs: list[Observation]) -> tuple[float, np.ndarray]:
    """Median wall time of ``step`` over the frames [ms] and its controls ``(N, 2)``."""
    for o in obs[:10]:
        step(o)
    ts, us = [], []
    for o in obs:
        t = time.perf_counter()
        us.append(step(o))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3, np.array(us)


def step_table() -> None:
    obs = observations(FRAMES)
    ctrl = CLFQPController()

    def clf_general(o: Observation) -> np.ndarray:
        x = torch.from_numpy(np.asarray(o.state, dtype=np.float64)).unsqueeze(0)
        return ctrl.control(x, torch.tensor([o.kappa], dtype=torch.float64)).reshape(2).numpy()

    torch.manual_seed(0)
    policy = LearnedPolicy(build_policy(PolicyConfig(kind="att_clf_state")))
    net = policy.net

    def state_general(o: Observation) -> np.ndarray:
        with torch.inference_mode():
            heads, _ = net.heads(policy.inputs(o))
            u = net.control(heads)
        return u.reshape(2).to(torch.float64).numpy()

    rows = {"CLF-QP": (clf_general, ctrl.act), "att-CLF (state)": (state_general, policy.act)}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in rows}
    diffs: dict[str, float] = {}
    for _ in range(ROUNDS):
        for name, (general, fast) in rows.items():
            t_general, u_general = per_step_ms(general, obs)
            t_fast, u_fast = per_step_ms(fast, obs)
            times[name].append((t_general, t_fast))
            diffs[name] = max(diffs.get(name, 0.0), float(np.abs(u_general - u_fast).max()))
    print(f"control step, batch 1, float64, 1 thread, median over {FRAMES} frames, median of {ROUNDS} rounds [ms]")
    print(f"{'controller':<16} {'general':>9} {'fast':>9} {'general/fast':>13} {'max |du|':>10}")
    for name, ts in times.items():
        g = statistics.median(t[0] for t in ts)
        f = statistics.median(t[1] for t in ts)
        print(f"{name:<16} {g:9.4f} {f:9.4f} {g / f:13.1f} {diffs[name]:10.2e}")


def layer_table() -> None:
    c = CLFQPConfig()
    print(f"\natt-CLF QP layer, float64, 1 thread, median of {REPS} calls x {ROUNDS} rounds [ms]")
    print(f"{'B':>5} {'path':>7} {'forward':>9} {'fwd+bwd':>9} {'solve':>9} {'fwd/solve':>10}")
    for B in (1, 50, 1024):
        args = frames(B)
        k1, k2, c1 = args[2].unbind(-1)
        P = clf_qp_problem(lane_keeping_clf(args[0], args[1], k1, k2, c1), args[3], c.eps, H=(c.H_a, c.H_omega),
                           slack_weight=c.slack_weight)
        for path in ("kernel", "tensor"):
            layer = AttCLFQP(AttCLFQPConfig(qp_path=path))
            grad_args = tuple(a.clone().requires_grad_() for a in args)

            def forward(layer: AttCLFQP = layer, args: tuple[torch.Tensor, ...] = args) -> None:
                with torch.no_grad():
                    layer(*args)

            def backward(layer: AttCLFQP = layer, args: tuple[torch.Tensor, ...] = grad_args) -> None:
                u, _ = layer(*args)
                u.sum().backward()

            def solve(P: tuple[torch.Tensor, ...] = P, path: str = path) -> None:
                with torch.no_grad():
                    solve_qp(*P, path=path)  # type: ignore[arg-type]

            res: dict[str, list[float]] = {"forward": [], "backward": [], "solve": []}
            for _ in range(ROUNDS):
                for name, fn in (("forward", forward), ("backward", backward), ("solve", solve)):
                    res[name].append(median_ms(fn))
            f, b, s = (statistics.median(res[k]) for k in ("forward", "backward", "solve"))
            print(f"{B:>5} {path:>7} {f:9.3f} {b:9.3f} {s:9.3f} {f / s:10.2f}")


def main() -> None:
    torch.set_num_threads(1)
    step_table()
    layer_table()


if __name__ == "__main__":
    main()
