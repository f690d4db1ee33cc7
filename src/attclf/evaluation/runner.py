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

import dataclasses
import hashlib
import json
import math
import os
import pickle
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from attclf import atomic
from attclf.control.base import Controller
from attclf.devices import resolve_device
from attclf.errors import UserError
from attclf.evaluation.controllers import (
    DEFAULT_UP_SAMPLES,
    ControllerSpec,
    EvaluationError,
    check_specs,
)
from attclf.evaluation.episode import make_env, run_episode
from attclf.evaluation.metrics import lambda_grid, summarize
from attclf.evaluation.sidecar import RECORD_VERSION, read_sidecar, sidecar_row, write_row
from attclf.evaluation.suite import SuiteConfig, versions
from attclf.methods import POLICY_KINDS, controller_name, method
from attclf.workers import Backend, WorkerError, check_backend, run_tasks

ControllerFactory = Callable[[], Controller]
Controllers = Mapping[str, "Controller | ControllerFactory"] | Sequence[ControllerSpec]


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


@dataclass(frozen=True)
class _Entry:
    """One controller as the runner sees it: ``source`` is an instance or a factory."""

    name: str
    source: Any
    observation: str
    spec: dict
    key: str | None  # resume key; None: not resumable (nothing says what the controller is)
    period: float | None


def _is_instance(obj: Any) -> bool:
    return isinstance(obj, Controller) and not isinstance(obj, ControllerSpec)


def _observation(obj: Any) -> str:
    # A controller (or a class, or a functools.partial of one) may say what it looks at.
    obs = getattr(obj, "observation", None) or getattr(getattr(obj, "func", None), "observation", None)
    if obs in ("image", "state"):
        return obs
    kind = getattr(obj, "kind", None)
    if kind in POLICY_KINDS:
        return method(controller_name(kind)).observation
    return "image"  # unknown: render; the episode is the same either way


def _period(obj: Any) -> float | None:
    period = getattr(obj, "control_period", None)
    return None if period is None else float(period)


def _check_period(name: str, period: float | None, suite: SuiteConfig) -> None:
    if period is not None and not math.isclose(period, suite.dt, rel_tol=1e-9, abs_tol=1e-12):
        raise EvaluationError(f"controller {name!r} runs at dt {period} s, the suite steps at dt {suite.dt} s; "
                              f"build it for the suite's dt (or change --dt)")


def run_key(describe: dict, suite: SuiteConfig) -> str:
    """Identifies an episode result: same controller (checkpoint bytes included), same suite."""
    blob = json.dumps({"spec": describe, "suite": suite.describe(), "record": RECORD_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _entries(controllers: Controllers, suite: SuiteConfig, device: str = "cpu") -> list[_Entry]:
    items: list[tuple[object, object]]
    if isinstance(controllers, Mapping):
        items = list(controllers.items())
    else:
        items = [(getattr(c, "name", None), c) for c in controllers]
    if not items:
        raise EvaluationError("no controllers to evaluate")
    out = []
    for name, obj in items:
        if not (isinstance(name, str) and name):
            raise EvaluationError(f"controllers need names (a mapping name -> controller), got {name!r}")
        if isinstance(obj, ControllerSpec):
            spec = obj if obj.name == name else dataclasses.replace(obj, name=name)
            if spec.checkpoint and spec.device != device:  # a learned controller: its network on the device
                spec = dataclasses.replace(spec, device=device)
            describe = spec.describe()
            out.append(_Entry(name, spec, spec.observation, describe, run_key(describe, suite), spec.control_period))
        elif _is_instance(obj) or callable(obj):
            describe_fn = getattr(obj, "describe", None)
            described = describe_fn() if callable(describe_fn) else None
            # What it is: the class of an instance, the class or function a factory calls.
            kind = getattr(obj, "func", obj) if not _is_instance(obj) else type(obj)
            desc = {"name": name, "type": f"{kind.__module__}.{getattr(kind, '__qualname__', repr(kind))}",
                    **(described or {})}
            out.append(_Entry(name, obj, _observation(obj), desc,
                              run_key(desc, suite) if described is not None else None,
                              _period(obj) if _is_instance(obj) else None))
        else:
            raise EvaluationError(f"controller {name!r}: expected a Controller (reset, act) or a factory "
                                  f"returning one, got {type(obj).__name__}")
    names = [e.name for e in out]
    if len(set(names)) != len(names):
        raise EvaluationError(f"controller names must be unique, got {names}")
    return out


def check_output(output: str) -> None:
    """``EvaluationError`` unless ``output`` can be written as a file (checked before any episode)."""
    path = Path(output)
    if path.is_dir():
        raise EvaluationError(f"--output {output!r} is a directory; give the path of the results file, "
                              f"e.g. {path / 'results.json'}")
    parent = path.parent if str(path.parent) else Path(".")
    existing = next((p for p in (parent, *parent.parents) if p.exists()), Path("."))
    if not existing.is_dir():
        raise EvaluationError(f"--output {output!r}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise EvaluationError(f"--output {output!r}: {existing} is not writable")


# --------------------------------------------------------------------------- workers

_W: dict = {}


def _init_worker(entries: list[_Entry], suite: SuiteConfig, record_episodes: int) -> None:
    # Batch-1 control steps: torch's intra-op threads only add overhead.
    torch.set_num_threads(1)
    _W.clear()
    _W.update(entries=entries, suite=suite, record=record_episodes, controllers={}, envs={}, parent=os.getppid())


def _run_task(task: tuple[int, int]) -> tuple[int, int, dict]:
    if os.getppid() != _W["parent"]:
        os._exit(1)  # the run that started this worker was killed: no orphaned work
    si, ei = task
    entry, suite = _W["entries"][si], _W["suite"]
    seed = suite.seeds[ei]
    first = si not in _W["controllers"]
    if first:
        ctrl = entry.source if _is_instance(entry.source) else entry.source()
        if not isinstance(ctrl, Controller):
            raise EvaluationError(f"controller {entry.name!r}: its factory returned {type(ctrl).__name__}, "
                                  f"not a Controller")
        _check_period(entry.name, _period(ctrl), suite)
        _W["controllers"][si] = ctrl
    render = entry.observation == "image"
    if render not in _W["envs"]:
        _W["envs"][render] = make_env(suite, render)
    try:
        rec = run_episode(_W["controllers"][si], _W["envs"][render], seed, record=ei < _W["record"], warmup=first)
    except Exception as exc:
        if isinstance(exc, UserError):
            raise
        raise RuntimeError(f"controller {entry.name!r}, episode seed {seed}: {type(exc).__name__}: {exc}") from exc
    return si, ei, rec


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
    entries = _entries(controllers, suite, device)
    if cfg.record_episodes > suite.episodes:
        raise EvaluationError(f"record_episodes must be an int in [0, {suite.episodes}], got {cfg.record_episodes!r}")
    for e in entries:
        _check_period(e.name, e.period, suite)
    cam = suite.env_config(render=True).camera
    check_specs([e.source for e in entries if isinstance(e.source, ControllerSpec)], (cam.height, cam.width))
    partial = partial_path_for(cfg.output) if cfg.output else None
    if cfg.output:
        check_output(cfg.output)
        if not cfg.resume and partial is not None and partial.exists():
            partial.unlink()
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
    # Episode-major order: an interrupted run has some of every controller.
    tasks = [(si, ei) for ei in range(suite.episodes) for si in range(len(entries)) if (si, ei) not in results]
    workers = cfg.workers or min(os.cpu_count() or 1, max(len(tasks), 1))
    in_process = cfg.backend == "local" and (workers == 1 or len(tasks) <= 1)
    if not in_process:
        for e in entries:
            try:
                pickle.dumps(e.source)
            except Exception as exc:
                raise EvaluationError(f"controller {e.name!r} cannot be sent to worker processes "
                                      f"({type(exc).__name__}: {exc}); pass a picklable factory, or workers=1") from exc
    total = len(entries) * suite.episodes
    from tqdm import tqdm

    bar = tqdm(total=total, initial=total - len(tasks), desc=f"evaluate {suite.name}/{suite.scenario}", unit="ep",
               disable=not cfg.progress, dynamic_ncols=True)
    sink = None
    if partial is not None and tasks:
        partial.parent.mkdir(parents=True, exist_ok=True)
        sink = partial.open("a")

    def collect(task: tuple[int, int], out: tuple[int, int, dict]) -> None:
        si, ei, rec = out
        results[(si, ei)] = rec
        key = entries[si].key
        if sink is not None and key is not None:
            write_row(sink, sidecar_row(key, ei, entries[si].name, suite.seeds[ei], rec))
        bar.update(1)

    try:
        if tasks and in_process:
            threads = torch.get_num_threads()
            try:
                _init_worker(entries, suite, cfg.record_episodes)
                for task in tasks:
                    collect(task, _run_task(task))
            finally:
                _W.clear()
                torch.set_num_threads(threads)
        elif tasks:
            run_tasks(_run_task, tasks, init=_init_worker, init_args=(entries, suite, cfg.record_episodes),
                      workers=workers, on_result=collect, backend=cfg.backend, address=cfg.address or None,
                      what="episode",
                      label=lambda t: f"controller {entries[t[0]].name!r}, episode seed {suite.seeds[t[1]]}")
    finally:
        bar.close()
        if sink is not None:
            sink.close()
    out = assemble_results(entries, suite, [[results[(si, ei)] for ei in range(suite.episodes)]
                                            for si in range(len(entries))], device)
    if cfg.output:
        write_results(cfg.output, out)
        if partial is not None:
            partial.unlink(missing_ok=True)
    return out


def assemble_results(entries: list[_Entry], suite: SuiteConfig, records: list[list[dict]],
                     device: str = "cpu") -> dict:
    """The results.json dict from per-controller episode records (suite order); ``device``:
    where the learned controllers ran."""
    lambdas = lambda_grid()
    out = {"suite": {**suite.describe(), "versions": versions(), "device": device}, "controllers": {}}
    for entry, recs in zip(entries, records):
        seeds = [int(r["seed"]) for r in recs]
        if seeds != suite.seeds:  # the comparison is paired: same episodes for every controller
            raise WorkerError(f"controller {entry.name!r}: episode seeds {seeds} are not the suite's {suite.seeds}")
        item = {"observation": entry.observation, "spec": entry.spec, **summarize(recs, lambdas)}
        trajs = [{"seed": r["seed"], **r["trajectory"]} for r in recs if "trajectory" in r]
        if trajs:
            item["trajectories"] = trajs
        out["controllers"][entry.name] = item
    return out


def write_results(path: str | Path, results: dict) -> Path:
    """Write results.json atomically (a crash mid-write keeps the previous file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic.write_json(path, results, indent=1)


def read_results(path: str | Path) -> dict:
    """Read a results.json written by :func:`write_results`."""
    return json.loads(Path(path).read_text())


def format_table(results: dict) -> str:
    """A plain-text table: one row per controller (Table 1 plus Table 2's columns)."""
    head = (f"{'controller':<22} {'obs':<5} {'mean|d| m':>9} {'to exit':>7} {'AUC':>6} {'interv/ep':>9} "
            f"{'off-lane':>8} {'|du_w| rad/s':>12} {'infer ms med':>12} {'p95':>7}")
    lines = [head, "-" * len(head)]
    for name, c in results["controllers"].items():
        lines.append(f"{name:<22} {c['observation']:<5} {c['mean_deviation_m']:>9.3f} "
                     f"{c['mean_deviation_until_exit_m']:>7.3f} {c['deviation_auc']:>6.3f} "
                     f"{c['interventions_per_episode']:>9.2f} {c['off_lane_rate']:>8.2f} "
                     f"{c['smoothness']['mean_abs_du_omega']:>12.4f} {c['inference_ms_median']:>12.2f} "
                     f"{c['inference_ms_p95']:>7.2f}")
    s = results["suite"]
    lines.append(f"suite {s['name']}: {s['episodes']} episodes x {s['steps']} steps (dt {s['dt']} s), seeds "
                 f"{s['seed']}..{s['seed'] + s['episodes'] - 1}, scenario {s['scenario']}")
    return "\n".join(lines)
