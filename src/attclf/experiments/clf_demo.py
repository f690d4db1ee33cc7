"""The classical CLF-QP lane keeper, closed loop on the true state, on random roads
(``attclf demo``).

:func:`run_demo` drives every road, writes ``<output>/clf_qp_demo.png`` (d(t), mu(t), u(t) and
the roads with the driven paths) and ``<output>/clf_qp_demo.json``, and returns the summary
(mean and max |d| per road, per-step controller time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from attclf import atomic
from attclf.control.clf_qp import CLFQPConfig, CLFQPController
from attclf.dynamics import VehicleParams
from attclf.evaluation.rollout import Trajectory, rollout
from attclf.experiments.threads import torch_threads
from attclf.road import Road, RoadConfig
from attclf.state import MU, PLANT, U_A, U_OMEGA, D, InitialStateConfig, S, V

#: Longest control period of the demo [s]: on 3 random roads x 100 steps, mean |d| is
#: 0.08-0.11 m for dt <= 0.2 s and 0.79 m at 0.3 s (the zero-order hold outruns the CLF).
MAX_DT = 0.2


@dataclass(frozen=True)
class DemoConfig:
    """The CLF-QP demo.

    Attributes:
        roads: number of random roads.
        seed: seed of the first road; road i uses seed + i.
        steps: control steps per run.
        dt: control period [s], in (0, MAX_DT].
        d0_max: largest initial lateral offset |d0| [m].
        mu0_max: largest initial heading error |mu0| [rad].
        v0: initial speed [m/s].
        output: folder for the plot and the JSON summary.
        controller: the CLF-QP parameters.
    """

    roads: int = 5
    seed: int = 0
    steps: int = 300
    dt: float = 0.1
    d0_max: float = 1.5
    mu0_max: float = 0.3
    v0: float = 8.0
    output: str = "runs/demo"
    controller: CLFQPConfig = field(default_factory=CLFQPConfig)

    def __post_init__(self) -> None:
        if self.roads < 1 or self.steps < 1:
            raise ValueError(f"DemoConfig needs roads >= 1, steps >= 1; got {self.roads}, {self.steps}")
        if not 0 < self.dt <= MAX_DT:
            raise ValueError(f"DemoConfig.dt must be in (0, {MAX_DT}] s, got {self.dt!r}: the CLF-QP holds its "
                             f"control for dt, and past {MAX_DT} s the car drifts off the lane between steps")
        try:
            _ = self.initial_state  # the property validates the start state
        except ValueError as exc:
            raise ValueError(f"DemoConfig: {exc}") from None

    @property
    def initial_state(self) -> InitialStateConfig:
        """The initial-state distribution: ``s = 0`` and exactly ``v0`` (the flat fields keep
        the flags as they are)."""
        return InitialStateConfig(d0_max=self.d0_max, mu0_max=self.mu0_max, v0=self.v0, v0_jitter=0.0, s0_max=0.0)


def initial_state(rng: np.random.Generator, cfg: DemoConfig) -> np.ndarray:
    """``(s, d, mu, v, delta)`` of :attr:`DemoConfig.initial_state`, drawing only ``d, mu``
    from ``rng``, in that order: its ``s`` and ``v`` are fixed, and ``InitialStateConfig.sample``
    would spend a draw on each of them."""
    init = cfg.initial_state
    x = np.zeros(len(PLANT))
    x[[D, MU, V]] = rng.uniform(-init.d0_max, init.d0_max), rng.uniform(-init.mu0_max, init.mu0_max), init.v0
    return x


def plot(runs: list[tuple[Road, Trajectory]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    ax_d, ax_mu, ax_road, ax_ua, ax_uw, ax_k = axes.ravel()
    for i, (road, tr) in enumerate(runs):
        c = f"C{i}"
        ax_d.plot(tr.t, tr.x[:, D], c, lw=1)
        ax_mu.plot(tr.t, tr.x[:, MU], c, lw=1)
        ax_ua.plot(tr.t[:-1], tr.u[:, U_A], c, lw=1)
        ax_uw.plot(tr.t[:-1], tr.u[:, U_OMEGA], c, lw=1)
        ax_k.plot(tr.t, tr.kappa, c, lw=1)
        g = road.grid()
        shown = g["s"] <= tr.x[-1, S] + 20.0
        ax_road.plot(g["x"][shown], g["y"][shown], color=c, lw=6, alpha=0.25)
        X, Y, _ = road.to_world(torch.as_tensor(tr.x[:, S]), torch.as_tensor(tr.x[:, D]), torch.as_tensor(tr.x[:, MU]))
        ax_road.plot(X.numpy(), Y.numpy(), c, lw=1)
    for ax, title, unit in ((ax_d, "lateral offset d", "m"), (ax_mu, "heading error mu", "rad"),
                            (ax_ua, "acceleration u_a", "m/s^2"), (ax_uw, "steering rate u_omega", "rad/s"),
                            (ax_k, "road curvature kappa", "1/m")):
        ax.set_title(title)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    ax_road.set_title("roads (wide band) and driven paths")
    ax_road.set_aspect("equal")
    ax_road.set_xlabel("x [m]")
    ax_road.set_ylabel("y [m]")
    fig.suptitle("CLF-QP lane keeping, state known")
    fig.tight_layout()
    atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def run_demo(cfg: DemoConfig) -> dict:
    """Drive ``cfg.roads`` random roads, write the plot and the JSON summary; return the summary."""
    with torch_threads(1):
        return _run(cfg)


def _run(cfg: DemoConfig) -> dict:
    params = VehicleParams()
    rng = np.random.default_rng(cfg.seed)
    controller = CLFQPController(cfg.controller, params)
    runs, rows = [], []
    for i in range(cfg.roads):
        road = Road.random(cfg.seed + i, RoadConfig())
        tr = rollout(controller, road, initial_state(rng, cfg), cfg.steps, cfg.dt, params)
        runs.append((road, tr))
        abs_d = np.abs(tr.x[1:, 1])
        rows.append({"road_seed": cfg.seed + i, "d0": float(tr.x[0, 1]), "mu0": float(tr.x[0, 2]),
                     "steps": int(len(tr.u)), "mean_abs_d": float(abs_d.mean()), "max_abs_d": float(abs_d.max()),
                     "step_ms_median": float(np.median(tr.step_ms)),
                     "step_ms_p95": float(np.percentile(tr.step_ms, 95))})
    all_d = np.concatenate([np.abs(tr.x[1:, 1]) for _, tr in runs])
    all_ms = np.concatenate([tr.step_ms for _, tr in runs])
    summary = {"config": asdict(cfg), "roads": rows, "mean_abs_d": float(all_d.mean()),
               "max_abs_d": float(all_d.max()), "step_ms_median": float(np.median(all_ms)),
               "step_ms_p95": float(np.percentile(all_ms, 95))}
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    plot(runs, out / "clf_qp_demo.png")
    atomic.write_json(out / "clf_qp_demo.json", summary)
    return summary
