"""One closed-loop episode of the suite and the environment it runs in."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from attclf.evaluation.controllers import attention_of, estimate_of, timed_act
from attclf.evaluation.metrics import obstacle_metrics, step_deviation
from attclf.evaluation.smoothness import control_smoothness
from attclf.evaluation.suite import SuiteConfig
from attclf.state import ATTENTION, PLANT, U_A, U_OMEGA, Layout

# The plant-state fields of a recorded trajectory (with t and kappa): all but the arc length.
_RECORDED = Layout(("d", "mu", "v", "delta"))

SCENE_FACTORS = ("time", "weather", "season", "center_line", "environment", "glare")

StepHook = Callable[[int, dict, dict, np.ndarray, object], None]


def make_env(suite: SuiteConfig, render: bool):
    """The suite's :class:`attclf.sim.LaneKeepingEnv` (intervention mode on)."""
    from attclf.sim import LaneKeepingEnv

    return LaneKeepingEnv(suite.env_config(render=render), road_in_info=True)


def episode_options(seed: int) -> dict:
    """Reset options of episode ``seed``: road and scene seeds are the episode seed itself, as in
    data generation (``attclf.data``), so a suite starting at ``HELDOUT_SEED`` never meets a
    training road or scene (``env.reset(seed=...)`` alone would draw them from a 31-bit stream)."""
    return {"road_seed": int(seed), "scene_seed": int(seed)}


def run_episode(controller, env, seed: int, record: bool = False, on_step: StepHook | None = None,
                warmup: bool = False) -> dict:
    """One closed-loop episode of ``env.config.max_steps`` steps from ``env.reset(seed=seed)``
    with road and scene seeds ``seed`` (:func:`episode_options`).

    Args:
        controller: any :class:`attclf.control.Controller`; ``reset()`` is called here (and
            ``reseed(seed)`` if it has one, so sampling controllers replay per episode). It
            sees each step through :func:`attclf.sim.observation.gate` with its ``reads``.
        env: a :class:`attclf.sim.LaneKeepingEnv`, normally in intervention mode.
        record: also return the trajectory (what the controller saw, its controls, attention).
        on_step: ``on_step(k, obs, info, u, controller)`` after the k-th control is computed,
            before the env steps (``obs`` is the frame the controller saw).
        warmup: call ``act`` once, untimed, before the episode (first-call imports and
            allocations are not inference time), then reset.

    Returns:
        ``seed``, ``abs_d (T,)`` [m] (see :mod:`attclf.evaluation.metrics`), ``step_ms (T,)``
        (``act`` alone), ``interventions``, ``first_exit`` (index of the first step that left
        the lane, or None), ``smoothness`` (``control_smoothness`` of the
        commands with ``dt``), ``scene`` (factors), with obstacles the fields of
        :func:`attclf.evaluation.metrics.obstacle_metrics` (a collision ends the episode), and
        ``trajectory`` when ``record``: lists
        ``t, d, mu, v, delta, kappa, u_a, u_omega, intervened`` (T each, the state the k-th
        control was computed from), ``k1, k2, c1`` and ``d_hat, mu_hat`` or ``None``.
    """
    from attclf.sim.observation import access_of, gate, to_observation

    cfg = env.config
    measured = any(cfg.sensor_noise)  # with sensor noise, controllers see the noisy v, delta
    access = access_of(controller)
    obs, info = env.reset(seed=int(seed), options=episode_options(seed))
    if warmup:
        controller.reset()
        controller.act(gate(to_observation(obs, info, measured), access))
    controller.reset()
    if hasattr(controller, "reseed"):
        controller.reseed(int(seed))
    T = cfg.max_steps
    u_all, ms = np.zeros((T, 2)), np.zeros(T)
    d_after, intervened = np.zeros(T), np.zeros(T, dtype=bool)
    track = ObstacleTrack.start(T, info.get("obstacle_truths"))
    traj = new_trajectory() if record else None
    count = int(info["interventions"])
    for k in range(T):
        o = to_observation(obs, info, measured)
        u, ms[k] = timed_act(controller, gate(o, access))
        u_all[k] = u
        if traj is not None:
            record_step(traj, o.t, o.state, o.kappa, attention_of(controller), estimate_of(controller))
        if on_step is not None:
            on_step(k, obs, info, u, controller)
        try:
            obs, _, terminated, _, info = env.step(u)
        except ValueError as exc:
            raise ValueError(f"episode seed {seed}, step {k}: {exc}") from exc
        d_after[k] = info["x"][1]
        intervened[k] = int(info["interventions"]) > count
        count = int(info["interventions"])
        if track is not None:
            track.step(k, info["s"], info["clearance"], info["collisions"])
        if terminated:  # a lane exit without intervention mode, or a collision
            u_all, ms, d_after, intervened = u_all[:k + 1], ms[:k + 1], d_after[:k + 1], intervened[:k + 1]
            break
    return episode_record(seed, cfg, u_all, ms, d_after, intervened, count, _env_scene(env, info), traj, track)


class ObstacleTrack:
    """An episode's obstacles and, per step, where the car went: what
    :func:`~attclf.evaluation.metrics.obstacle_metrics` needs, filled alike by both runners.

    Attributes:
        truths: the road's obstacles ``(K, 4)`` [m].
        s_after, clearance: after each step ``(T,)`` [m] (the env's ``info["s"]``,
            ``info["clearance"]``).
        collisions: the episode's count so far.
    """

    def __init__(self, T: int, truths: np.ndarray) -> None:
        self.truths = np.asarray(truths, dtype=np.float64)
        self.s_after, self.clearance = np.zeros(T), np.zeros(T)
        self.collisions = 0

    @classmethod
    def start(cls, T: int, truths: np.ndarray | None) -> ObstacleTrack | None:
        """A track for an episode whose env has obstacles (``truths`` given), else ``None``."""
        return None if truths is None else cls(T, truths)

    def step(self, k: int, s: float, clearance: float, collisions: int) -> None:
        self.s_after[k], self.clearance[k], self.collisions = s, clearance, int(collisions)

    def metrics(self, abs_d: np.ndarray) -> dict:
        """The record's obstacle fields for the episode's ``abs_d (T',)`` (``T' <= T`` steps run)."""
        n = len(abs_d)
        return obstacle_metrics(abs_d, self.s_after[:n], self.truths, self.clearance[:n], self.collisions)


def new_trajectory() -> dict[str, list]:
    """Empty per-step lists of a recorded trajectory (filled by :func:`record_step`)."""
    return {k: [] for k in ("t", *_RECORDED.names, "kappa", *ATTENTION.names, "d_hat", "mu_hat")}


def record_step(traj: dict[str, list], t: float, state: np.ndarray, kappa: float,
                attention: tuple[float, float, float] | None, estimate: tuple[float, float] | None) -> None:
    """Append one step: the full (ungated) observation ``t, state (5,), kappa`` the control was
    computed from, and the controller's attention ``(k1, k2, c1)`` and estimate ``(d_hat,
    mu_hat)`` (``None``: it has none)."""
    for name, value in zip(("t", *_RECORDED.names, "kappa"), (t, *np.asarray(state)[PLANT.take(_RECORDED)], kappa)):
        traj[name].append(float(value))
    for name, value in zip(ATTENTION.names, attention or (None,) * 3):
        traj[name].append(value)
    for name, value in zip(("d_hat", "mu_hat"), estimate or (None,) * 2):
        traj[name].append(value)


def episode_record(seed: int, cfg, u: np.ndarray, ms: np.ndarray, d_after: np.ndarray, intervened: np.ndarray,
                   interventions: int, scene: dict, traj: dict[str, list] | None = None,
                   obstacles: ObstacleTrack | None = None) -> dict:
    """The record of one finished episode (the layout :func:`run_episode` documents), from its
    ``T`` steps: controls ``u (T, 2)``, ``act`` times ``ms (T,)``, ``d`` after each step
    ``d_after (T,)`` [m], the intervention flags ``(T,)`` and count, the scene factors, the
    trajectory lists of :func:`record_step` (or ``None``) and the :class:`ObstacleTrack` (or
    ``None``: no obstacles). Both runners build their records here, so their metrics are
    computed alike."""
    abs_d = step_deviation(d_after, intervened, cfg.road.width)
    out = {
        "seed": int(seed),
        "abs_d": abs_d.tolist(),
        "step_ms": np.asarray(ms, dtype=np.float64).tolist(),
        "interventions": int(interventions),
        "first_exit": int(np.argmax(intervened)) if intervened.any() else None,
        "smoothness": control_smoothness(u, dt=cfg.dt).as_dict(),
        "scene": scene,
    }
    if obstacles is not None:
        out.update(obstacles.metrics(abs_d))
    if traj is not None:
        n = len(u)
        lists: dict = {k: (v[:n] if any(x is not None for x in v) else None) for k, v in traj.items()}
        lists.update(u_a=u[:, U_A].tolist(), u_omega=u[:, U_OMEGA].tolist(), intervened=intervened.tolist())
        out["trajectory"] = lists
    return out


def _env_scene(env, info: dict) -> dict:
    scene = getattr(getattr(env, "core", None), "scenes", [None])[0]
    if scene is None:  # an env without a LaneKeepingCore: what its info says
        return {k: (bool(v) if k == "glare" else v) for k, v in info.get("scene", {}).items() if k in SCENE_FACTORS}
    return scene_factors(scene)


def scene_factors(scene) -> dict:
    """The factors of a :class:`attclf.sim.scene.Scene` recorded per episode (``glare`` as a bool)."""
    # Scene.describe() merges factors and parameter values, and the float parameter "glare"
    # shadows the boolean factor of the same name; the factors keep both apart.
    return {k: (bool(v) if k == "glare" else v) for k, v in scene.factors.items() if k in SCENE_FACTORS}
