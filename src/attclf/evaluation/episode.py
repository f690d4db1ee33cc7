"""One closed-loop episode of the suite and the environment it runs in."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from attclf.evaluation.controllers import attention_of, estimate_of, timed_act
from attclf.evaluation.metrics import step_deviation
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
            ``reseed(seed)`` if it has one, so sampling controllers replay per episode).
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
        commands with ``dt``), ``scene`` (factors), and ``trajectory`` when ``record``: lists
        ``t, d, mu, v, delta, kappa, u_a, u_omega, intervened`` (T each, the state the k-th
        control was computed from), ``k1, k2, c1`` and ``d_hat, mu_hat`` or ``None``.
    """
    from attclf.sim import to_observation

    cfg = env.config
    measured = any(cfg.sensor_noise)  # with sensor noise, controllers see the noisy v, delta
    obs, info = env.reset(seed=int(seed), options=episode_options(seed))
    if warmup:
        controller.reset()
        controller.act(to_observation(obs, info, measured))
    controller.reset()
    if hasattr(controller, "reseed"):
        controller.reseed(int(seed))
    T = cfg.max_steps
    u_all, ms = np.zeros((T, 2)), np.zeros(T)
    d_after, intervened = np.zeros(T), np.zeros(T, dtype=bool)
    traj: dict[str, list] = {k: [] for k in ("t", *_RECORDED.names, "kappa", *ATTENTION.names, "d_hat", "mu_hat")}
    count = int(info["interventions"])
    for k in range(T):
        o = to_observation(obs, info, measured)
        u, ms[k] = timed_act(controller, o)
        u_all[k] = u
        if record:
            for name, value in zip(("t", *_RECORDED.names, "kappa"), (o.t, *o.state[PLANT.take(_RECORDED)], o.kappa)):
                traj[name].append(float(value))
            att, est = attention_of(controller), estimate_of(controller)
            for name, value in zip(ATTENTION.names, att or (None,) * 3):
                traj[name].append(value)
            for name, value in zip(("d_hat", "mu_hat"), est or (None,) * 2):
                traj[name].append(value)
        if on_step is not None:
            on_step(k, obs, info, u, controller)
        try:
            obs, _, terminated, _, info = env.step(u)
        except ValueError as exc:
            raise ValueError(f"episode seed {seed}, step {k}: {exc}") from exc
        d_after[k] = info["x"][1]
        intervened[k] = int(info["interventions"]) > count
        count = int(info["interventions"])
        if terminated:  # only without intervention mode
            u_all, ms, d_after, intervened = u_all[:k + 1], ms[:k + 1], d_after[:k + 1], intervened[:k + 1]
            break
    out = {
        "seed": int(seed),
        "abs_d": step_deviation(d_after, intervened, cfg.road.width).tolist(),
        "step_ms": ms.tolist(),
        "interventions": count,
        "first_exit": int(np.argmax(intervened)) if intervened.any() else None,
        "smoothness": control_smoothness(u_all, dt=cfg.dt).as_dict(),
        "scene": _scene_factors(env, info),
    }
    if record:
        n = len(u_all)
        recorded: dict[str, list | None] = {k: (v[:n] if any(x is not None for x in v) else None)
                                            for k, v in traj.items()}
        recorded.update(u_a=u_all[:, U_A].tolist(), u_omega=u_all[:, U_OMEGA].tolist(), intervened=intervened.tolist())
        out["trajectory"] = recorded
    return out


def _scene_factors(env, info: dict) -> dict:
    # info["scene"] merges factors and parameter values, and the float parameter "glare"
    # shadows the boolean factor of the same name; the Scene object keeps both apart.
    scene = getattr(getattr(env, "core", None), "scenes", [None])[0]
    factors = scene.factors if scene is not None else info.get("scene", {})
    return {k: (bool(v) if k == "glare" else v) for k, v in factors.items() if k in SCENE_FACTORS}
