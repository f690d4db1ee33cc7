"""Obstacle-suite episodes driven step by step, for what ``results_obstacles.json`` does not keep.

Two uses, one loop (:func:`drive_track`, the suite's env, its seeds, the gate and the controllers
built by name as ``attclf evaluate`` builds them):

* :func:`episode_tracks`: the car's path ``(s, d)`` [m] in the road's curvilinear frame, the
  step of a collision and the steps whose barrier was infeasible (a controller's
  ``last_infeasible``), per controller on a few episodes: the data of the report's top-view
  figure (:mod:`attclf.report.obstacle_figure`). The evaluation's records hold summaries and
  ``d``, not the arc length; driving the few episodes of a figure again costs seconds.
* :func:`reference_results`: lane keeping alone on the same episodes with no obstacle on the
  road, ``|d|`` over the steps that the obstacle suite counts as away from where its obstacles
  stand (:func:`attclf.evaluation.metrics.obstacle_metrics`): the reference of "the barrier
  costs little lane keeping" (``obstacle_reference.json``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from attclf.evaluation import SuiteConfig, build_controller, parse_controllers
from attclf.evaluation.controllers import ControllerSpec
from attclf.evaluation.episode import episode_options, make_env
from attclf.evaluation.metrics import obstacle_metrics, step_deviation
from attclf.evaluation.suite import OBSTACLES

__all__ = ["drive_track", "episode_tracks", "last_infeasible", "reference_results", "suite_specs", "with_slots"]


def suite_specs(names: Sequence[str], suite: SuiteConfig, checkpoints: Sequence[str] = ()) -> list[ControllerSpec]:
    """The specs of ``names`` as the evaluation runs them on ``suite``: the NMPC with one
    obstacle slot per obstacle on a suite with obstacles (the expert sees them)."""
    return with_slots(parse_controllers(list(names), list(checkpoints), dt=suite.dt), suite)


def with_slots(specs: Sequence[ControllerSpec], suite: SuiteConfig) -> list[ControllerSpec]:
    """``specs`` with an NMPC given one obstacle slot per obstacle of ``suite`` (as the
    evaluation's runner does); unchanged on a suite without obstacles."""
    slots = suite.obstacles.count if suite.obstacles is not None else 0
    return [dataclasses.replace(s, obstacle_slots=slots) if s.base == "nmpc" and slots else s for s in specs]


def drive_track(controller, env, seed: int) -> dict[str, Any]:
    """One episode of ``env`` (``env.config.max_steps`` steps, road and scene seeds ``seed``).

    Returns:
        ``seed``; ``s``, ``d`` [m]: the car's arc length and lateral offset at the start and
        after each step (``T + 1`` each); ``d_after`` [m] and ``intervened`` after each step
        (``T``); ``collision``: the index into ``s`` of the first state that overlaps an obstacle,
        or None; ``infeasible``: the indices into ``s`` of the states whose control came from a
        barrier that admitted none (empty when the controller reports no such thing);
        ``interventions``: the indices into ``s`` of the states an intervention put back in the lane;
        ``obstacles``: the road's truths ``(K, 4)`` as lists (empty without obstacles).
    """
    from attclf.sim.observation import access_of, gate, to_observation

    measured = any(env.config.sensor_noise)
    access = access_of(controller)
    obs, info = env.reset(seed=int(seed), options=episode_options(seed))
    controller.reset()
    if hasattr(controller, "reseed"):
        controller.reseed(int(seed))
    truths = np.asarray(info.get("obstacle_truths", np.zeros((0, 4))), dtype=np.float64).reshape(-1, 4)
    s, d = [float(info["x"][0])], [float(info["x"][1])]
    d_after: list[float] = []
    intervened: list[bool] = []
    infeasible: list[int] = []
    collision = None
    count = int(info["interventions"])
    for k in range(env.config.max_steps):
        u = controller.act(gate(to_observation(obs, info, measured), access))
        if last_infeasible(controller):
            infeasible.append(k)
        obs, _, terminated, _, info = env.step(u)
        s.append(float(info["s"]))
        d.append(float(info["x"][1]))
        d_after.append(float(info["x"][1]))
        intervened.append(int(info["interventions"]) > count)
        count = int(info["interventions"])
        if info.get("collision") and collision is None:
            collision = k + 1
        if terminated:
            break
    return {"seed": int(seed), "s": s, "d": d, "d_after": d_after, "intervened": intervened,
            "collision": collision, "infeasible": infeasible, "obstacles": truths.tolist(),
            "interventions": [k + 1 for k, jumped in enumerate(intervened) if jumped]}


def last_infeasible(controller) -> bool:
    """Whether the controller's last control came from a barrier that admitted none: its
    ``last_infeasible`` (the CBF-CLF-QP), or its network's (the learned barrier policies behind
    :class:`~attclf.policies.controller.LearnedPolicy`; a bool tensor); False for controllers
    without a barrier."""
    flag = getattr(controller, "last_infeasible", None)
    if flag is None:
        flag = getattr(getattr(controller, "net", None), "last_infeasible", None)
    if flag is None:
        return False
    return bool(flag.any()) if hasattr(flag, "any") else bool(flag)


def _drive(spec: ControllerSpec, suite: SuiteConfig, seeds: Sequence[int]) -> list[dict[str, Any]]:
    from attclf.experiments.threads import torch_threads

    env = make_env(suite, render=spec.observation == "image")
    with torch_threads(1):
        controller = build_controller(spec)
        return [drive_track(controller, env, seed) for seed in seeds]


def episode_tracks(specs: Sequence[ControllerSpec], suite: SuiteConfig, seeds: Sequence[int]) -> dict[str, Any]:
    """The top-view figure's data: every controller of ``specs`` on the episodes ``seeds`` of the
    obstacle suite ``suite``.

    Returns:
        ``suite`` (its description), ``footprint`` (the classical barrier's
        :class:`~attclf.clf.barrier.Footprint`: its boundary is drawn around each obstacle) and
        ``episodes``: one ``{seed, obstacles (K, 4), tracks {name: track}}`` per seed, each track
        :func:`drive_track`'s without the per-step ``d_after`` and ``intervened``.
    """
    from attclf.control.cbf_clf_qp import CBFConfig

    if suite.obstacles is None:
        raise ValueError(f"episode_tracks needs an obstacle suite, got scenario {suite.scenario!r}")
    driven = {spec.name: _drive(spec, suite, seeds) for spec in specs}
    episodes = []
    for i, seed in enumerate(seeds):
        tracks = {name: {k: v for k, v in runs[i].items() if k not in ("d_after", "intervened", "obstacles", "seed")}
                  for name, runs in driven.items()}
        obstacles = next(iter(driven.values()))[i]["obstacles"] if driven else []
        episodes.append({"seed": int(seed), "obstacles": obstacles, "tracks": tracks})
    return {"suite": suite.describe(), "footprint": dataclasses.asdict(CBFConfig().footprint), "episodes": episodes}


def reference_results(specs: Sequence[ControllerSpec], suite: SuiteConfig) -> dict[str, Any]:
    """Lane keeping alone on the episodes of the obstacle suite ``suite`` without its obstacles.

    Returns:
        A results-like dict: ``suite`` (the obstacle suite's description, ``reference: true``)
        and ``controllers {name: {observation, mean_deviation_away_m, away_steps, episodes}}``,
        each episode row ``{seed, mean_abs_d_away, steps_away}`` (``mean_abs_d_away`` None for an
        episode without a step away from where the obstacles stand).
    """
    from attclf.sim.obstacles import draw_obstacles

    if suite.obstacles is None:
        raise ValueError(f"reference_results needs an obstacle suite, got scenario {suite.scenario!r}")
    plain = dataclasses.replace(suite, scenario="normal")
    width = plain.env_config(render=False).road.width
    out: dict[str, Any] = {"suite": {**suite.describe(), "reference": True}, "controllers": {}}
    road_env = make_env(plain, render=False)
    for spec in specs:
        rows = []
        for track in _drive(spec, plain, suite.seeds):
            road_env.reset(seed=track["seed"], options=episode_options(track["seed"]))
            truths = draw_obstacles(track["seed"], road_env.road, OBSTACLES).truths  # where the suite puts them
            n = len(track["d_after"])
            m = obstacle_metrics(step_deviation(np.array(track["d_after"]), np.array(track["intervened"]), width),
                                 np.array(track["s"][1:]), truths, np.zeros(n), 0)
            rows.append({"seed": track["seed"], "mean_abs_d_away": m["mean_abs_d_away"], "steps_away": m["steps_away"]})
        steps = sum(r["steps_away"] for r in rows)
        pooled = sum(r["mean_abs_d_away"] * r["steps_away"] for r in rows if r["steps_away"])
        out["controllers"][spec.name] = {"observation": spec.observation, "away_steps": steps,
                                         "mean_deviation_away_m": pooled / steps if steps else None, "episodes": rows}
    return out
