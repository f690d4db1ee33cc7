"""Running the suite: one episode, many episodes across processes, resume, results.json.

:func:`evaluate_controllers` checks and loads everything first (unknown names, missing or
wrong-kind checkpoints, image sizes fail before any episode runs), then runs every
(controller, episode) pair in a pool of spawned worker processes. Each worker builds each
controller once (the NMPC's CasADi problem, a policy network) and one environment per
"renders or not" (state controllers skip the camera: the episode is the same, the seed fixes
road, scene and pose). Each finished episode is appended to a sidecar JSON-lines file, so an
interrupted run loses at most the episodes in flight and a rerun with the same arguments
resumes; the sidecar is removed once results.json is written.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from attclf.evaluation.controllers import (ControllerSpec, EvaluationError, attention_of, build_controller,
                                           check_specs, estimate_of, timed_act)
from attclf.evaluation.metrics import lambda_grid, step_deviation, summarize
from attclf.evaluation.suite import SuiteConfig, versions
from attclf.smoothness import control_smoothness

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
        (``act`` alone), ``interventions``, ``smoothness`` (``control_smoothness`` of the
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
    traj: dict[str, list] = {k: [] for k in ("t", "d", "mu", "v", "delta", "kappa", "k1", "k2", "c1", "d_hat", "mu_hat")}
    count = int(info["interventions"])
    for k in range(T):
        o = to_observation(obs, info, measured)
        u, ms[k] = timed_act(controller, o)
        u_all[k] = u
        if record:
            for name, value in zip(("t", "d", "mu", "v", "delta", "kappa"), (o.t, *o.state[1:5], o.kappa)):
                traj[name].append(float(value))
            att, est = attention_of(controller), estimate_of(controller)
            for name, value in zip(("k1", "k2", "c1"), att or (None,) * 3):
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
        "smoothness": control_smoothness(u_all, dt=cfg.dt).as_dict(),
        "scene": _scene_factors(env, info),
    }
    if record:
        n = len(u_all)
        traj = {k: (v[:n] if any(x is not None for x in v) else None) for k, v in traj.items()}
        traj.update(u_a=u_all[:, 0].tolist(), u_omega=u_all[:, 1].tolist(), intervened=intervened.tolist())
        out["trajectory"] = traj
    return out


def _scene_factors(env, info: dict) -> dict:
    # info["scene"] merges factors and parameter values, and the float parameter "glare"
    # shadows the boolean factor of the same name; the Scene object keeps both apart.
    scene = getattr(getattr(env, "core", None), "scenes", [None])[0]
    factors = scene.factors if scene is not None else info.get("scene", {})
    return {k: (bool(v) if k == "glare" else v) for k, v in factors.items() if k in SCENE_FACTORS}


# --------------------------------------------------------------------------- workers

_W: dict = {}


def _init_worker(specs: list[ControllerSpec], suite: SuiteConfig, record_episodes: int) -> None:
    # Batch-1 control steps: torch's intra-op threads only add overhead (DESIGN.md).
    torch.set_num_threads(1)
    _W.clear()
    _W.update(specs=specs, suite=suite, record=record_episodes, controllers={}, envs={})


def _run_task(task: tuple[int, int]) -> tuple[int, int, dict]:
    si, ei = task
    spec, suite = _W["specs"][si], _W["suite"]
    seed = suite.seeds[ei]
    first = si not in _W["controllers"]
    if first:
        _W["controllers"][si] = build_controller(spec)
    render = spec.observation == "image"
    if render not in _W["envs"]:
        _W["envs"][render] = make_env(suite, render)
    try:
        rec = run_episode(_W["controllers"][si], _W["envs"][render], seed, record=ei < _W["record"], warmup=first)
    except Exception as exc:
        raise RuntimeError(f"controller {spec.name!r}, episode seed {seed}: {type(exc).__name__}: {exc}") from exc
    return si, ei, rec


# --------------------------------------------------------------------------- resume

def run_key(spec: ControllerSpec, suite: SuiteConfig) -> str:
    """Identifies an episode result: same controller (checkpoint bytes included), same suite."""
    blob = json.dumps({"spec": spec.describe(), "suite": suite.describe()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _read_partial(path: Path) -> dict[tuple[str, int], dict]:
    done: dict[tuple[str, int], dict] = {}
    if not path.is_file():
        return done
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            done[(row["key"], int(row["episode"]))] = row["record"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue  # a line cut short by an interruption
    return done


def partial_path_for(output: str | Path) -> Path:
    """The sidecar of ``output``: ``results.json`` -> ``results.json.partial.jsonl``."""
    output = Path(output)
    return output.with_name(output.name + ".partial.jsonl")


# --------------------------------------------------------------------------- the suite

def evaluate_controllers(specs: list[ControllerSpec], suite: SuiteConfig, workers: int = 0, progress: bool = True,
                         record_episodes: int = 0, partial_path: str | Path | None = None) -> dict:
    """Closed-loop evaluation of ``specs`` over ``suite``; returns the results.json dict.

    Args:
        specs: controllers (see :func:`attclf.evaluation.controllers.parse_controllers`).
        suite: the episodes.
        workers: processes; 0 = one per CPU core (at most one per task); 1 = in this process.
        progress: show a tqdm bar over episodes.
        record_episodes: keep the trajectories of the first K episodes (``trajectories``).
        partial_path: sidecar JSON-lines file of finished episodes; rows of the same
            controller and suite found there are reused (resume). None: no sidecar.

    Raises:
        EvaluationError: bad input, before any episode runs.
    """
    if not specs:
        raise EvaluationError("no controllers to evaluate")
    if not (isinstance(workers, int) and workers >= 0):
        raise EvaluationError(f"workers must be an int >= 0, got {workers!r}")
    if not (isinstance(record_episodes, int) and 0 <= record_episodes <= suite.episodes):
        raise EvaluationError(f"record_episodes must be an int in [0, {suite.episodes}], got {record_episodes!r}")
    cam = suite.env_config(render=True).camera
    check_specs(specs, (cam.height, cam.width))
    keys = [run_key(s, suite) for s in specs]
    results: dict[tuple[int, int], dict] = {}
    partial = Path(partial_path) if partial_path is not None else None
    if partial is not None:
        done = _read_partial(partial)
        for si, key in enumerate(keys):
            for ei in range(suite.episodes):
                rec = done.get((key, ei))
                if rec is not None and (ei >= record_episodes or "trajectory" in rec):
                    results[(si, ei)] = rec
    # Episode-major order: an interrupted run has some of every controller.
    tasks = [(si, ei) for ei in range(suite.episodes) for si in range(len(specs)) if (si, ei) not in results]
    total = len(specs) * suite.episodes
    from tqdm import tqdm

    bar = tqdm(total=total, initial=total - len(tasks), desc=f"evaluate {suite.name}/{suite.scenario}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    sink = None
    if partial is not None and tasks:
        partial.parent.mkdir(parents=True, exist_ok=True)
        sink = partial.open("a")
    workers = workers or min(os.cpu_count() or 1, max(len(tasks), 1))

    def collect(si: int, ei: int, rec: dict) -> None:
        results[(si, ei)] = rec
        if sink is not None:
            sink.write(json.dumps({"key": keys[si], "episode": ei, "name": specs[si].name, "record": rec}) + "\n")
            sink.flush()
        bar.update(1)

    try:
        if tasks and (workers == 1 or len(tasks) == 1):
            threads = torch.get_num_threads()
            try:
                _init_worker(specs, suite, record_episodes)
                for task in tasks:
                    collect(*_run_task(task))
            finally:
                _W.clear()
                torch.set_num_threads(threads)
        elif tasks:
            ctx = mp.get_context("spawn")  # fork after torch/CasADi initialised threads can deadlock
            with ctx.Pool(workers, initializer=_init_worker, initargs=(specs, suite, record_episodes)) as pool:
                for si, ei, rec in pool.imap_unordered(_run_task, tasks, chunksize=1):
                    collect(si, ei, rec)
    finally:
        bar.close()
        if sink is not None:
            sink.close()
    return assemble_results(specs, suite, [[results[(si, ei)] for ei in range(suite.episodes)]
                                           for si in range(len(specs))])


def assemble_results(specs: list[ControllerSpec], suite: SuiteConfig, records: list[list[dict]]) -> dict:
    """The results.json dict from per-controller episode records (suite order)."""
    lambdas = lambda_grid()
    out = {"suite": {**suite.describe(), "versions": versions()}, "controllers": {}}
    for spec, recs in zip(specs, records):
        entry = {"observation": spec.observation, "spec": spec.describe(), **summarize(recs, lambdas)}
        trajs = [{"seed": r["seed"], **r["trajectory"]} for r in recs if "trajectory" in r]
        if trajs:
            entry["trajectories"] = trajs
        out["controllers"][spec.name] = entry
    return out


def write_results(path: str | Path, results: dict) -> Path:
    """Write results.json atomically (a crash mid-write keeps the previous file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, path)
    return path


def read_results(path: str | Path) -> dict:
    """Read a results.json written by :func:`write_results`."""
    return json.loads(Path(path).read_text())
