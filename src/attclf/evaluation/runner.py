"""Running the suite: controllers given as objects, workers, resume, results.json.

:func:`evaluate` takes controllers as objects: :class:`attclf.control.Controller` instances
or factories (zero-argument callables that build one, such as a
:class:`~attclf.evaluation.controllers.ControllerSpec`), keyed by their results.json names.
It checks everything first (unknown names, missing or wrong-kind checkpoints, image sizes, a
controller's control period against the suite's ``dt``, the output path), then runs every
(controller, episode) pair in this process or on supervised workers
(:mod:`attclf.workers`: a local process pool or Ray). Each worker builds each
controller once (the NMPC's CasADi problem, a policy network) and one environment per
"renders or not" (state controllers skip the camera: the episode is the same, the seed fixes
road, scene and pose). Each finished episode is appended to a sidecar JSON-lines file, so an
interrupted run loses at most the episodes in flight and a rerun with the same arguments
resumes; the sidecar is removed once results.json is written. Every controller drives the
same episodes (seeds ``suite.seeds``): the comparison is paired.
"""

from __future__ import annotations

import math
import os
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import torch

from attclf.control.base import Controller
from attclf.devices import resolve_device
from attclf.errors import UserError
from attclf.evaluation.controllers import (
    DEFAULT_UP_SAMPLES,
    ControllerSpec,
    EvaluationError,
    check_specs,
)
from attclf.evaluation.entries import (
    Controllers,
    Entry,
    check_period,
    controller_entries,
    is_instance,
    period_of,
    run_key,
)
from attclf.evaluation.episode import make_env, run_episode
from attclf.evaluation.lockstep import batched, run_lockstep
from attclf.evaluation.results import (
    assemble_results,
    check_output,
    format_table,
    read_results,
    write_results,
)
from attclf.evaluation.sidecar import RECORD_VERSION, read_sidecar, sidecar_row, write_row
from attclf.evaluation.suite import SuiteConfig
from attclf.workers import Backend, WorkerError, check_backend, run_tasks

__all__ = ["RECORD_VERSION", "RUNNERS", "EvaluateConfig", "WorkerError", "assemble_results", "check_output", "evaluate",
           "format_table", "partial_path_for", "read_results", "run_key", "write_results"]

Runner = Literal["lockstep", "episode"]
RUNNERS: tuple[str, ...] = get_args(Runner)



@dataclass(frozen=True)
class EvaluateConfig:
    """How to run an evaluation (what to run is the suite and the controllers).

    Attributes:
        output: path of results.json; empty: write nothing (no file, no resume sidecar).
        workers: worker processes; 0 = one per CPU core; 1 = in the calling process.
        record_episodes: store the trajectories (d, mu, u, attention) of the first K episodes.
        uncertainty: samples N of uncertainty propagation for a bare "+up" suffix.
        resume: reuse finished episodes from the sidecar <output>.partial.jsonl.
        progress: show a progress bar.
        backend: ``local`` (process pool) or ``ray`` (one Ray task per episode).
        address: an existing Ray cluster to run on (``--backend ray``); empty: a local one.
        device: where learned controllers given as specs run their networks: ``cpu``, ``cuda``
            or ``auto`` (CUDA when torch sees a GPU); resolved once, recorded in results.json's
            ``suite.device``. Controllers given as objects run where they were built.
        runner: ``lockstep`` (chunks of up to ``batch`` episodes side by side,
            :mod:`attclf.evaluation.lockstep`) or ``episode`` (one episode at a time, the
            reference). Controllers without a batched form run per episode either way.
        batch: episodes per lockstep chunk (a worker task, rendered in one pass); more
            workers than chunks get smaller chunks.
    """

    output: str = "results.json"
    workers: int = 0
    record_episodes: int = 0
    uncertainty: int = DEFAULT_UP_SAMPLES
    resume: bool = True
    progress: bool = True
    backend: Backend = "local"
    address: str = ""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    runner: Runner = "lockstep"
    batch: int = 64

    def __post_init__(self) -> None:
        if not isinstance(self.output, str):
            raise ValueError(f"EvaluateConfig.output must be a path, got {self.output!r}")
        if not (isinstance(self.workers, int) and self.workers >= 0):
            raise ValueError(f"EvaluateConfig.workers must be an int >= 0, got {self.workers!r}")
        if not (isinstance(self.record_episodes, int) and self.record_episodes >= 0):
            raise ValueError(f"EvaluateConfig.record_episodes must be an int >= 0, got {self.record_episodes!r}")
        if not (isinstance(self.uncertainty, int) and self.uncertainty >= 1):
            raise ValueError(f"EvaluateConfig.uncertainty must be an int >= 1, got {self.uncertainty!r}")
        check_backend(self.backend, self.address or None)
        if self.device not in ("auto", "cpu", "cuda"):
            raise EvaluationError(f"EvaluateConfig.device must be auto, cpu or cuda, got {self.device!r}")
        if self.runner not in RUNNERS:
            raise EvaluationError(f"EvaluateConfig.runner must be one of {RUNNERS}, got {self.runner!r}")
        if not (isinstance(self.batch, int) and not isinstance(self.batch, bool) and self.batch >= 1):
            raise EvaluationError(f"EvaluateConfig.batch must be an int >= 1, got {self.batch!r}")


# --------------------------------------------------------------------------- workers

_W: dict = {}

#: A task: controller ``si`` on the suite's episodes ``eis`` (one, or a lockstep chunk).
Task = tuple[int, tuple[int, ...]]


def _init_worker(entries: list[Entry], suite: SuiteConfig, record_episodes: int, batch: int = 0) -> None:
    """``batch``: episodes per lockstep chunk (0: the per-episode runner)."""
    # Batch-1 control steps: torch's intra-op threads only add overhead.
    torch.set_num_threads(1)
    _W.clear()
    _W.update(entries=entries, suite=suite, record=record_episodes, lockstep=batch > 0, batch=batch, controllers={},
              batched={}, envs={}, renderer=None, parent=os.getppid())


def _controller(si: int) -> tuple[Controller, bool]:
    """Controller ``si`` of this worker (built on first use) and whether this is its first use."""
    entry = _W["entries"][si]
    first = si not in _W["controllers"]
    if first:
        ctrl = entry.source if is_instance(entry.source) else entry.source()
        if not isinstance(ctrl, Controller):
            raise EvaluationError(f"controller {entry.name!r}: its factory returned {type(ctrl).__name__}, "
                                  f"not a Controller")
        check_period(entry.name, period_of(ctrl), _W["suite"])
        _W["controllers"][si] = ctrl
        _W["batched"][si] = batched(ctrl) if _W["lockstep"] else None
    return _W["controllers"][si], first


def _run_task(task: Task) -> list[tuple[int, int, dict]]:
    if os.getppid() != _W["parent"]:
        os._exit(1)  # the run that started this worker was killed: no orphaned work
    si, eis = task
    entry, suite = _W["entries"][si], _W["suite"]
    seeds = [suite.seeds[ei] for ei in eis]
    ctrl, first = _controller(si)
    render = entry.observation == "image"
    try:
        if _W["batched"][si] is not None:
            if render and _W["renderer"] is None:
                from attclf.sim.render import Renderer

                # A whole chunk in one render pass: per frame, cheaper than the default 16.
                _W["renderer"] = Renderer(suite.env_config(render=True).camera, chunk=max(16, _W["batch"]))
            recs = run_lockstep(_W["batched"][si], suite, seeds, render, [ei < _W["record"] for ei in eis],
                                warmup=first, renderer=_W["renderer"] if render else None)
        else:
            if render not in _W["envs"]:
                _W["envs"][render] = make_env(suite, render)
            recs = [run_episode(ctrl, _W["envs"][render], seed, record=ei < _W["record"], warmup=first and j == 0)
                    for j, (ei, seed) in enumerate(zip(eis, seeds))]
    except Exception as exc:
        if isinstance(exc, UserError):
            raise
        where = f"episode seed {seeds[0]}" if len(seeds) == 1 else f"episode seeds {seeds[0]}..{seeds[-1]}"
        raise RuntimeError(f"controller {entry.name!r}, {where}: {type(exc).__name__}: {exc}") from exc
    return [(si, ei, rec) for ei, rec in zip(eis, recs)]


def _lockstep_capable(entry: Entry) -> bool:
    """Whether ``entry`` has a batched form (decided before any worker builds it)."""
    if isinstance(entry.source, ControllerSpec):
        return entry.source.base not in ("nmpc", "cbf-clf")
    return is_instance(entry.source) and batched(entry.source) is not None


# --------------------------------------------------------------------------- resume

def partial_path_for(output: str | Path) -> Path:
    """The sidecar of ``output``: ``results.json`` -> ``results.json.partial.jsonl``."""
    output = Path(output)
    return output.with_name(output.name + ".partial.jsonl")


# --------------------------------------------------------------------------- the suite

def evaluate(controllers: Controllers, suite: SuiteConfig, config: EvaluateConfig | None = None) -> dict:
    """Closed-loop evaluation of ``controllers`` over ``suite``; returns the results.json dict.

    Args:
        controllers: ``{name: controller or factory}``, or a list of
            :class:`~attclf.evaluation.controllers.ControllerSpec` (named by ``spec.name``).
            With worker processes (``workers != 1``) instances and factories must pickle; a
            factory is called once per worker. A controller with a ``control_period`` (the
            NMPC's ``dt``) must match ``suite.dt``. Only specs and objects with a
            ``describe()`` dict are resumed from the sidecar.
        suite: the episodes.
        config: how to run (default: in memory, nothing written, process pool, progress bar).

    Raises:
        EvaluationError: bad input, before any episode runs.
        WorkerError: a worker failed to start or died; finished episodes stay in the sidecar.
    """
    cfg = EvaluateConfig(output="") if config is None else config
    device = resolve_device(cfg.device, EvaluationError)
    entries = _checked_entries(controllers, suite, cfg, device)
    partial = _prepare_output(cfg)
    results = _finished(entries, suite, cfg, partial)
    tasks, workers = _plan(entries, suite, cfg, results)
    _run(tasks, workers, entries, suite, cfg, results, partial)
    out = assemble_results(entries, suite, [[results[(si, ei)] for ei in range(suite.episodes)]
                                            for si in range(len(entries))], device)
    if partial is not None:
        write_results(cfg.output, out)
        partial.unlink(missing_ok=True)
    return out


def _checked_entries(controllers: Controllers, suite: SuiteConfig, cfg: EvaluateConfig, device: str) -> list[Entry]:
    """The controllers as entries, every check that needs no episode done (names, periods,
    checkpoints and their image sizes, record_episodes)."""
    entries = controller_entries(controllers, suite, device)
    if cfg.record_episodes > suite.episodes:
        raise EvaluationError(f"record_episodes must be an int in [0, {suite.episodes}], got {cfg.record_episodes!r}")
    for e in entries:
        check_period(e.name, e.period, suite)
    cam = suite.env_config(render=True).camera
    check_specs([e.source for e in entries if isinstance(e.source, ControllerSpec)], (cam.height, cam.width))
    return entries


def _prepare_output(cfg: EvaluateConfig) -> Path | None:
    """The sidecar path (None: nothing is written), after checking the output path; without
    ``resume`` an old sidecar is removed."""
    partial = partial_path_for(cfg.output) if cfg.output else None
    if partial is not None:
        check_output(cfg.output)
        if not cfg.resume and partial.exists():
            partial.unlink()
    return partial


def _finished(entries: list[Entry], suite: SuiteConfig, cfg: EvaluateConfig,
              partial: Path | None) -> dict[tuple[int, int], dict]:
    """The episode records ``{(controller, episode): record}`` the sidecar already holds."""
    results: dict[tuple[int, int], dict] = {}
    if partial is not None:
        # Checked before any episode runs: a malformed row is refused naming file, line, field.
        resume = read_sidecar(partial, {e.key: e.name for e in entries if e.key is not None}, suite)
        for si, e in enumerate(entries):
            for ei in range(suite.episodes):
                rec = resume.records.get((e.key, ei)) if e.key is not None else None
                if rec is not None and (ei >= cfg.record_episodes or "trajectory" in rec):
                    results[(si, ei)] = rec
        if resume.records or resume.foreign or resume.cut:
            print(f"attclf evaluate: {resume.describe(partial, len(results))}", file=sys.stderr)
    return results


def _plan(entries: list[Entry], suite: SuiteConfig, cfg: EvaluateConfig,
          results: dict[tuple[int, int], dict]) -> tuple[list[Task], int]:
    """The tasks still to run and the workers to run them on.

    Per controller, its missing episodes in lockstep chunks (at most ``cfg.batch``, and at
    least as many chunks as workers), or one task per episode for the per-episode runner and
    controllers without a batched form. Chunk-major order: an interrupted run has some of
    every controller.
    """
    todo = [[ei for ei in range(suite.episodes) if (si, ei) not in results] for si in range(len(entries))]
    missing = sum(len(t) for t in todo)
    workers = cfg.workers or min(os.cpu_count() or 1, max(missing, 1))
    if cfg.backend == "local" and workers == 1:
        workers = 1
    per_controller: list[list[tuple[int, ...]]] = []
    for e, eis in zip(entries, todo):
        if not eis or cfg.runner != "lockstep" or not _lockstep_capable(e):
            per_controller.append([(ei,) for ei in eis])
            continue
        chunks = max(math.ceil(len(eis) / cfg.batch), min(workers, len(eis)))
        size = math.ceil(len(eis) / chunks)
        per_controller.append([tuple(eis[i:i + size]) for i in range(0, len(eis), size)])
    tasks = [(si, chunk[j]) for j in range(max((len(c) for c in per_controller), default=0))
             for si, chunk in enumerate(per_controller) if j < len(chunk)]
    return tasks, workers


def _run(tasks: list[Task], workers: int, entries: list[Entry], suite: SuiteConfig, cfg: EvaluateConfig,
         results: dict[tuple[int, int], dict], partial: Path | None) -> None:
    """Run ``tasks`` here or on the workers; each finished episode goes into ``results`` and
    the sidecar as it arrives."""
    in_process = cfg.backend == "local" and (workers == 1 or len(tasks) <= 1)
    if tasks and not in_process:
        for e in entries:
            try:
                pickle.dumps(e.source)
            except Exception as exc:
                raise EvaluationError(f"controller {e.name!r} cannot be sent to worker processes "
                                      f"({type(exc).__name__}: {exc}); pass a picklable factory, or workers=1") from exc
    total = len(entries) * suite.episodes
    from tqdm import tqdm

    bar = tqdm(total=total, initial=len(results), desc=f"evaluate {suite.name}/{suite.scenario}", unit="ep",
               disable=not cfg.progress, dynamic_ncols=True)
    sink = None
    if partial is not None and tasks:
        partial.parent.mkdir(parents=True, exist_ok=True)
        sink = partial.open("a")

    def collect(task: Task, out: list[tuple[int, int, dict]]) -> None:
        for si, ei, rec in out:
            results[(si, ei)] = rec
            key = entries[si].key
            if sink is not None and key is not None:
                write_row(sink, sidecar_row(key, ei, entries[si].name, suite.seeds[ei], rec))
            bar.update(1)

    init_args = (entries, suite, cfg.record_episodes, cfg.batch if cfg.runner == "lockstep" else 0)
    try:
        if tasks and in_process:
            threads = torch.get_num_threads()
            try:
                _init_worker(*init_args)
                for task in tasks:
                    collect(task, _run_task(task))
            finally:
                _W.clear()
                torch.set_num_threads(threads)
        elif tasks:
            run_tasks(_run_task, tasks, init=_init_worker, init_args=init_args, workers=min(workers, len(tasks)),
                      on_result=collect, backend=cfg.backend, address=cfg.address or None, what="episode chunk",
                      label=lambda t: f"controller {entries[t[0]].name!r}, episode seeds "
                                      f"{[suite.seeds[ei] for ei in t[1]]}")
    finally:
        bar.close()
        if sink is not None:
            sink.close()
