"""Policy speed: per-step inference at batch 1 on one CPU thread, and training throughput.

    .venv/bin/python benchmarks/bench_policies.py [--steps 300] [--train-steps 5] [--threads-train 2]

Inference: ``LearnedPolicy.act(obs)`` (the Controller call evaluation makes: numpy in,
float32 network under ``torch.inference_mode``, QP, numpy out) on 64 x 160 frames, minimum, median and
90th percentile of the wall time over ``--steps`` calls after a warm-up, and the median CPU time
of the calling thread (``time.thread_time``, less affected by other processes on a shared
machine), for the QP in float64 and float32.
Targets: att-CLF (image) <= 2.5 ms, V-E2E <= 2 ms, att-CLF (state) <= 0.5 ms.

Training: optimizer steps (forward, loss, backward, Adam) on batches of 8 windows x 8 frames
of the synthetic dataset; throughput in frames per second.

Timings on a shared machine vary with its load: the script prints the load average next to
the table.

Before/after comparisons in one run: ``--compare SRC [SRC ...]`` times the control step of each
source tree (``PYTHONPATH=SRC``, e.g. ``git archive <commit> src | tar -x -C /tmp/before``) in
subprocesses that alternate for ``--rounds`` rounds, on the same frames: ``LearnedPolicy.act``
per policy and the att-CLF image step with uncertainty propagation at N = 1, 10, 50
(``observe`` + ``UncertaintyPropagation.control``)::

    .venv/bin/python benchmarks/bench_policies.py --compare /tmp/before/src src --rounds 3 --steps 200
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
import torch

from attclf.control.base import Observation
from attclf.policies import POLICY_KINDS, LearnedPolicy, PolicyConfig, build_policy, policy_inputs
from attclf.training.losses import imitation_loss
from attclf.training.synthetic import SyntheticConfig, SyntheticLaneDataset

TARGET_MS = {"v_e2e": 2.0, "e2e_clf": None, "att_clf_image": 2.5, "att_clf_state": 0.5}


def bench_inference(kind: str, qp_dtype: str, steps: int, data: SyntheticLaneDataset) -> tuple[float, ...]:
    torch.manual_seed(0)
    pol = LearnedPolicy(build_policy(PolicyConfig(kind=kind, qp_dtype=qp_dtype)))
    frames = data.image[0].permute(0, 2, 3, 1).numpy()          # (L, H, W, 3)
    states = data.state[0].double().numpy()
    obs = [Observation(state=states[t, :5], kappa=float(states[t, 5]), image=np.ascontiguousarray(frames[t]))
           for t in range(len(frames))]
    pol.reset()
    for t in range(30):
        pol.act(obs[t % len(obs)])
    times, cpu = [], []
    for t in range(steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        pol.act(obs[t % len(obs)])
        cpu.append((time.thread_time() - c0) * 1e3)
        times.append((time.perf_counter() - t0) * 1e3)
    return (float(np.min(times)), float(np.median(times)), float(np.percentile(times, 90)), float(np.median(cpu)))


def bench_training(kind: str, steps: int, data: SyntheticLaneDataset, batch: int = 8) -> float:
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind=kind))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    b = torch.utils.data.default_collate([data[i] for i in range(batch)])

    def step() -> None:
        terms = imitation_loss(net(policy_inputs(kind, b["state"], b["image"])), b)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * b["valid"].numel() / (time.perf_counter() - t0)


COMPARE_KINDS = ("v_e2e", "att_clf_image", "att_clf_state")
COMPARE_SAMPLES = (1, 10, 50)


def compare_worker(steps: int) -> dict[str, list[list[float]]]:
    """Wall and CPU times [ms] of every step (only APIs that older trees have too)."""
    data = SyntheticLaneDataset(SyntheticConfig(episodes=2, episode_len=64, seq_len=8, window_stride=8))
    frames = data.image[0].permute(0, 2, 3, 1).numpy()
    states = data.state[0].double().numpy()
    obs = [Observation(state=states[t, :5], kappa=float(states[t, 5]), image=np.ascontiguousarray(frames[t]))
           for t in range(len(frames))]

    def run(fn) -> list[list[float]]:
        for t in range(30):
            fn(t)
        wall, cpu = [], []
        for t in range(steps):
            t0, c0 = time.perf_counter(), time.thread_time()
            fn(t)
            cpu.append((time.thread_time() - c0) * 1e3)
            wall.append((time.perf_counter() - t0) * 1e3)
        return [wall, cpu]

    out = {}
    for kind in COMPARE_KINDS:
        torch.manual_seed(0)
        pol = LearnedPolicy(build_policy(PolicyConfig(kind=kind)))
        pol.reset()
        out[kind] = run(lambda t, pol=pol: pol.act(obs[t % len(obs)]))
    try:
        from attclf.uncertainty import UncertaintyConfig, UncertaintyPropagation
    except ImportError:
        return out
    torch.manual_seed(0)
    pol = LearnedPolicy(build_policy(PolicyConfig(kind="att_clf_image")))
    for n in COMPARE_SAMPLES:
        prop = UncertaintyPropagation(UncertaintyConfig(num_samples=n), clf=pol.net.config.clf)
        pol.reset()

        def step(t: int, prop: UncertaintyPropagation = prop) -> None:
            heads = pol.observe(obs[t % len(obs)])
            with torch.inference_mode():
                prop.control(heads)

        out[f"image+prop N={n}"] = run(step)
    return out


def compare(srcs: list[str], rounds: int, steps: int) -> None:
    acc: dict[str, dict[str, list[list[float]]]] = {src: {} for src in srcs}
    for _ in range(rounds):
        for src in srcs:
            env = dict(os.environ, PYTHONPATH=os.path.abspath(src), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                       OPENBLAS_NUM_THREADS="1")
            res = subprocess.run([sys.executable, __file__, "--worker", "--steps", str(steps)], env=env,
                                 capture_output=True, text=True, check=True)
            for key, (wall, cpu) in json.loads(res.stdout.splitlines()[-1]).items():
                a = acc[src].setdefault(key, [[], []])
                a[0] += wall
                a[1] += cpu
    print(f"\ncontrol step [ms], 1 thread, {rounds} alternating rounds x {steps} steps per tree; "
          f"wall median [min] / CPU median; load average {os.getloadavg()[0]:.2f}")
    print(f"{'':20s}" + "".join(f"{src[-28:]:>30s}" for src in srcs))
    for key in acc[srcs[0]]:
        cells = []
        for src in srcs:
            if key not in acc[src]:
                cells.append(f"{'n/a':>30s}")
                continue
            wall, cpu = (np.array(x) for x in acc[src][key])
            cells.append(f"{np.median(wall):7.2f} [{wall.min():5.2f}] / {np.median(cpu):5.2f}".rjust(30))
        print(f"{key:20s}" + "".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="timed control steps per policy")
    ap.add_argument("--train-steps", type=int, default=5, help="timed optimizer steps per policy")
    ap.add_argument("--threads-train", type=int, default=2, help="torch threads for the training benchmark")
    ap.add_argument("--compare", nargs="+", metavar="SRC", help="compare the control step of these source trees")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds for --compare")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        torch.set_num_threads(1)
        print(json.dumps(compare_worker(args.steps)))
        return
    if args.compare:
        compare(args.compare, args.rounds, args.steps)
        return
    data = SyntheticLaneDataset(SyntheticConfig(episodes=8, episode_len=64, seq_len=8, window_stride=8))

    torch.set_num_threads(1)
    rows = []
    for kind in POLICY_KINDS:
        f64 = bench_inference(kind, "float64", args.steps, data)
        f32 = bench_inference(kind, "float32", args.steps, data)
        rows.append([kind, f64, f32])
    torch.set_num_threads(args.threads_train)
    for row in rows:
        row.append(bench_training(row[0], args.train_steps, data))

    print(f"\npolicy speed [ms/step], 64x160 frames, inference at batch 1 on 1 thread, training on {args.threads_train} "
          f"threads (batch 8 x 8 frames); load average {os.getloadavg()[0]:.2f}")
    print(f"{'policy':<15} {'QP f64: wall min/med/p90 | CPU med':>35} {'QP f32: wall min/med/p90 | CPU med':>35} "
          f"{'target':>7} {'train frames/s':>15}")
    for kind, f64, f32, thr in rows:
        target = TARGET_MS[kind]
        cell = lambda t: f"{t[0]:.2f} / {t[1]:.2f} / {t[2]:.2f} | {t[3]:.2f}"  # noqa: E731
        print(f"{kind:<15} {cell(f64):>35} {cell(f32):>35} {(f'{target:.1f}' if target else '-'):>7} {thr:>15.0f}")


if __name__ == "__main__":
    main()
