"""Per-step latency of uncertainty propagation (Sec. 4.2) on one CPU thread.

Times, for N = 1, 10, 50, 200 state samples:

* ``propagate``: sampling, the N att-CLF QPs as one batch, the KDE and the argmax;
* the whole image policy step (CNN, LSTM, heads, then the same propagation), if
  :mod:`attclf.policies` is available.

The paper (2080Ti GPU): 28 / 43 / 50 ms for 1 / 10 / 50 samples. Run:
``.venv/bin/python benchmarks/bench_uncertainty.py [--repeats 200]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from attclf.uncertainty import UncertaintyConfig, UncertaintyPropagation, propagate

SAMPLE_COUNTS = (1, 10, 50, 200)


def timeit(fn, repeats: int, warmup: int = 10) -> tuple[float, float, float]:
    """Median and minimum wall time and median CPU time of this thread [ms] (the minimum and
    the CPU time are the numbers least disturbed by other processes on a shared machine; the
    median wall time is the typical step)."""
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu.append((time.thread_time() - c0) * 1e3)
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return statistics.median(times), times[0], statistics.median(cpu)


def bench_propagate(cfg: UncertaintyConfig, repeats: int) -> tuple[float, float, float]:
    f64 = torch.float64
    mean = torch.tensor([-0.5, 0.005, 0.01], dtype=f64)
    log_var = torch.log(torch.tensor([0.15, 0.02, 0.004], dtype=f64) ** 2)
    u_ref = torch.tensor([0.3, 0.0], dtype=f64)
    gen = torch.Generator().manual_seed(0)

    def step():
        with torch.inference_mode():
            propagate(mean, log_var, 8.0, 0.02, 0.8, 0.5, 1.0, u_ref, cfg, gen)

    return timeit(step, repeats)


def bench_policy(num_samples: int, repeats: int, probes: str) -> tuple[float, float, float] | None:
    try:
        from attclf.policies import PolicyConfig, PolicyInputs, build_policy
    except ImportError:
        return None
    torch.manual_seed(0)
    net = build_policy(PolicyConfig(kind="att_clf_image")).eval()
    bc = net.config.backbone
    image = torch.randint(0, 255, (1, 1, 3, bc.height, bc.width), dtype=torch.uint8)
    inputs = PolicyInputs(sensors=torch.tensor([[[8.0, 0.01]]]), image=image)
    prop = UncertaintyPropagation(UncertaintyConfig(num_samples=num_samples, probes=probes), clf=net.config.clf)
    state = {"hidden": None}

    def step():
        with torch.inference_mode():
            heads, state["hidden"] = net.heads(inputs, state["hidden"])
            prop.control(heads)

    return timeit(step, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--no-policy", action="store_true", help="skip the image-policy timing")
    args = parser.parse_args()
    torch.set_num_threads(1)

    rows = []
    for n in SAMPLE_COUNTS:
        row = {"N": n}
        for name, cfg in (("samples", UncertaintyConfig(num_samples=n)),
                          ("omega-grid", UncertaintyConfig(num_samples=n, dims="omega", probes="grid")),
                          ("joint-grid", UncertaintyConfig(num_samples=n, probes="grid"))):
            row[name] = bench_propagate(cfg, args.repeats)
        if not args.no_policy:
            row["policy"] = bench_policy(n, args.repeats, "samples")
        rows.append(row)

    cols = [c for c in rows[0] if c != "N"]
    print("uncertainty propagation, one CPU thread, float64 QP; ms per step: wall median [min] {CPU median}")
    print("  samples:    propagate, joint KDE, probes = the N samples (default)")
    print("  omega-grid: propagate, KDE on u_omega, 101-point grid")
    print("  joint-grid: propagate, joint KDE, 29x101 grid")
    print("  policy:     att-CLF image policy step (CNN, LSTM, heads, N QPs, KDE, argmax), default options;"
          " target <= 3 ms at N = 50")
    header = f"{'N':>5} | " + " | ".join(f"{c:>25}" for c in cols)
    print(f"(machine load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores)")
    print(header)
    print("-" * len(header))
    for row in rows:
        cells = []
        for c in cols:
            v = row[c]
            cells.append(f"{'n/a':>25}" if v is None else f"{v[0]:8.2f} [{v[1]:6.2f}] {{{v[2]:5.2f}}}")
        print(f"{row['N']:>5} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
