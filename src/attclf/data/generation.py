"""Guided dataset generation (paper Sec. 5.1): perturbed rollouts labelled by the NMPC expert.

The unit of work is a *chunk*: ``episodes_per_chunk`` consecutive episodes driven side by side
in one :class:`~attclf.sim.core.LaneKeepingCore` (so one renderer call draws all their frames)
and written together as ``chunk-NNNNNN.h5``. A chunk is written atomically
(:mod:`attclf.atomic`), so a chunk file either exists complete or not at all; a restart
discards temporary leftovers and skips chunks whose file exists, after checking that each
carries this dataset's identity (kind, schema, config hash, seed, chunk index): a chunk of
another dataset is refused, naming the file and the field. A chunk's content is
a function of the config and the chunk index alone (not of the worker or of what ran before),
so an interrupted and resumed run gives the same frames as an uninterrupted one.
"""

from __future__ import annotations

import copy
import json
import math
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from attclf.control.base import Observation
from attclf.control.nmpc import NMPCController, NMPCCounters
from attclf.data.chunkfile import ChunkResult, jsonable, write_chunk
from attclf.data.config import GenerateConfig
from attclf.data.folder import dataset_folder
from attclf.data.schema import FALLBACKS, OBSTACLE_SLOTS, chunk_name, open_chunk
from attclf.dynamics import STATE_DIM, VehicleParams
from attclf.sim.core import LaneKeepingCore
from attclf.sim.obstacles import obstacle_slots, relative
from attclf.sim.render import Renderer
from attclf.workers import in_process, run_tasks

__all__ = ["ChunkResult", "GenerateSummary", "generate", "rollout_chunk", "write_chunk"]

def _clones(base: NMPCController, n: int) -> list[NMPCController]:
    """``n`` independent expert instances sharing ``base``'s built CasADi solver.

    Building the solver costs about 0.5 s; all per-episode state (plan, warm start, previous
    control, counters) lives in the controller object, not in the solver, so shallow copies
    with fresh state are independent experts as long as they are called one at a time.
    """
    out = []
    for _ in range(n):
        c = copy.copy(base)
        c.total_counters = NMPCCounters()
        c.reset()
        out.append(c)
    return out


_RECORDED = ("image", "state", "control", "action", "valid", "disturbed", "step", "success", "return_status",
             "fallback", "iterations", "solve_ms")


@dataclass
class _Episodes:
    """The episodes of one chunk, driven side by side: the simulator, one expert and one
    disturbance stream per episode."""

    ids: list[int]
    seeds: list[int]
    core: LaneKeepingCore
    experts: list[NMPCController]
    rngs: list[np.random.Generator]


def _start_episodes(cfg: GenerateConfig, chunk: int, expert: NMPCController, renderer: Renderer | None) -> _Episodes:
    """Reset one car per episode of ``chunk``; road and scene seeds are the episode seed
    itself, so training roads and scenes are exactly those with seeds below EVAL_SEED_START."""
    ids = list(cfg.chunk_episodes(chunk))
    core = LaneKeepingCore(len(ids), cfg.env_config(), renderer=renderer)
    seeds = [cfg.seed + e for e in ids]
    for i, seed in enumerate(seeds):
        core.reset_car(i, np.random.default_rng([seed, 0]), {"road_seed": seed, "scene_seed": seed})
    return _Episodes(ids, seeds, core, _clones(expert, len(ids)), [np.random.default_rng([s, 1]) for s in seeds])


class _Disturbances:
    """Executed action = label + noise + (now and then) a constant offset for a few steps,
    clipped to the action box; one episode's draws come from its own generator only."""

    def __init__(self, cfg: GenerateConfig, n: int) -> None:
        self.dc, self.high = cfg.disturbance, cfg.env_config().action_high
        self.noise_std = np.asarray(self.dc.noise_std)
        self.amp = np.array([self.dc.u_a_amp, self.dc.u_omega_amp])
        self.left = np.zeros(n, dtype=np.int64)  # steps left of the running disturbance
        self.offset = np.zeros((n, 2))

    def apply(self, i: int, t: int, u: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
        """The executed action of episode ``i`` at step ``t`` for label ``u``, and whether a
        disturbance is running."""
        dc = self.dc
        if self.left[i] == 0 and t >= dc.warmup and rng.random() < dc.p_start:
            self.left[i] = rng.integers(dc.duration[0], dc.duration[1] + 1)
            self.offset[i] = rng.uniform(-1.0, 1.0, 2) * self.amp
        disturbed = bool(self.left[i] > 0)
        a = u + rng.normal(0.0, 1.0, 2) * self.noise_std + (self.offset[i] if disturbed else 0.0)
        # The executed action is ours to choose; keeping it in the action box is part of the
        # disturbance's definition (the label u is never altered).
        self.left[i] = max(self.left[i] - 1, 0)
        return np.clip(a, -self.high, self.high), disturbed


def _record(r: dict[str, list], t: int, image: np.ndarray, state: np.ndarray, u: np.ndarray, a: np.ndarray,
            disturbed: bool, st: Any) -> None:
    """Append one frame of one episode: the camera frame (HWC -> CHW), the state with kappa,
    the label, the executed action and the expert's status."""
    values = (image.transpose(2, 0, 1), state, u, a, bool(st.success and st.fallback == "none"), disturbed, t,
              bool(st.success), st.return_status, FALLBACKS.index(st.fallback), st.iterations, st.solve_ms)
    for key, value in zip(_RECORDED, values):
        r[key].append(value)


def _assemble(eps: _Episodes, rec: list[dict[str, list]], terminated: np.ndarray) -> dict[str, Any]:
    """The chunk's arrays, episode-major, under the names of the file format."""
    lengths = np.array([len(r["step"]) for r in rec], dtype=np.int64)
    cat: dict[str, Any] = {k: np.concatenate([np.asarray(r[k]) for r in rec]) if k != "return_status"
           else [s for r in rec for s in r[k]] for k in _RECORDED}
    return {
        "image": np.ascontiguousarray(cat["image"], dtype=np.uint8),
        "state": cat["state"].astype(np.float32).reshape(-1, STATE_DIM + 1),
        "control": cat["control"].astype(np.float32).reshape(-1, 2),
        "action": cat["action"].astype(np.float32).reshape(-1, 2),
        "valid": cat["valid"].astype(bool), "disturbed": cat["disturbed"].astype(bool),
        "episode": np.repeat(np.asarray(eps.ids, dtype=np.int64), lengths),
        "step": cat["step"].astype(np.int64),
        "status/success": cat["success"].astype(bool), "status/return_status": cat["return_status"],
        "status/fallback": cat["fallback"].astype(np.uint8), "status/iterations": cat["iterations"].astype(np.int32),
        "status/solve_ms": cat["solve_ms"].astype(np.float32),
        "episodes/id": np.asarray(eps.ids, dtype=np.int64), "episodes/seed": np.asarray(eps.seeds, dtype=np.int64),
        "episodes/start": np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64),
        "episodes/length": lengths, "episodes/terminated": terminated,
        "episodes/failures": np.array([len(r["valid"]) - sum(r["valid"]) for r in rec], dtype=np.int64),
        "episodes/scene": [json.dumps(s, sort_keys=True, default=jsonable) for s in eps.core.scene_info],
        **({} if "obstacles" not in rec[0] else {
            "obstacles": np.concatenate([np.asarray(r["obstacles"]) for r in rec]).astype(np.float32).reshape(
                -1, OBSTACLE_SLOTS, 4),
            "obstacle_present": np.concatenate([np.asarray(r["obstacle_present"]) for r in rec]).astype(bool).reshape(
                -1, OBSTACLE_SLOTS)}),
    }


def rollout_chunk(cfg: GenerateConfig, chunk: int, expert: NMPCController, renderer: Renderer | None = None,
                  progress: Any = None) -> dict[str, Any]:
    """Drive the episodes of ``chunk`` side by side; label every frame with the expert.

    Stages: :func:`_start_episodes` (cars, experts, generators), per step the expert's label,
    :class:`_Disturbances` for the executed action and :func:`_record`, then one batched
    simulator step; :func:`_assemble` concatenates the frames.

    Args:
        cfg: the dataset config.
        chunk: chunk index, ``0 <= chunk < cfg.n_chunks``.
        expert: a built NMPC expert (cloned per episode, see :func:`_clones`).
        renderer: a renderer to reuse (built from ``cfg`` when ``None``).
        progress: object with ``add(n)`` told of every recorded frame (or ``None``).

    Returns:
        per-frame arrays (episode-major: all frames of the chunk's first episode, then the
        second's, ...) under the names of :data:`attclf.data.schema.FRAME_DATASETS` and the
        episode table under ``episodes/...``.
    """
    eps = _start_episodes(cfg, chunk, expert, renderer)
    core, n, dt = eps.core, len(eps.ids), cfg.nmpc.dt
    noise = _Disturbances(cfg, n)
    alive = np.ones(n, dtype=bool)
    terminated = np.zeros(n, dtype=bool)
    keys = (*_RECORDED, "obstacles", "obstacle_present") if cfg.obstacles else _RECORDED
    rec: list[dict[str, list]] = [{k: [] for k in keys} for _ in range(n)]
    for t in range(cfg.steps):
        kappa, images = core.kappa(), core.images()
        actions = np.zeros((n, 2))
        for i in np.flatnonzero(alive):
            x = core.x[i].copy()
            truths = core.obstacles[i].truths if cfg.obstacles else None
            u = eps.experts[i].act(Observation(state=x, kappa=float(kappa[i]), image=None, road=core.roads[i], t=t * dt,
                                               obstacles=truths))
            actions[i], disturbed = noise.apply(i, t, u, eps.rngs[i])
            _record(rec[i], t, images[i], np.r_[x, kappa[i]], u, actions[i], disturbed, eps.experts[i].last_status)
            if cfg.obstacles:  # the slots the frame shows, relative to the car (docs/dataset_schema.md)
                slots, present = obstacle_slots(relative(core.obstacles[i], x), OBSTACLE_SLOTS)
                rec[i]["obstacles"].append(slots)
                rec[i]["obstacle_present"].append(present)
        if progress is not None:
            progress.add(int(alive.sum()))
        if t == cfg.steps - 1:
            break
        _, off, _ = core.step(actions, active=alive)
        terminated |= off
        alive &= ~off
        if not alive.any():
            break
    return _assemble(eps, rec, terminated)


# ------------------------------------------------------------------------------ workers

_WORKER: dict[str, Any] = {}


class _Counter:
    """``add(n)`` onto a shared integer (a ``multiprocessing.Value``, or nothing when None).
    A worker whose parent dies is ended by :mod:`attclf.workers`, not here."""

    def __init__(self, value: Any = None) -> None:
        self.value = value

    def add(self, n: int) -> None:
        if self.value is None:
            return
        with self.value.get_lock():
            self.value.value += n


class _Bar(_Counter):
    """Progress straight onto a tqdm bar (in-process runs)."""

    def __init__(self, bar: Any) -> None:
        super().__init__()
        self.bar = bar

    def add(self, n: int) -> None:
        self.bar.update(n)


def _init_worker(cfg: GenerateConfig, counter: Any) -> None:
    import torch

    # One thread per process: small per-frame work, and the processes already fill the cores.
    torch.set_num_threads(1)
    _WORKER.update(cfg=cfg, progress=_Counter(counter), expert=NMPCController(cfg.expert, VehicleParams()),
                   renderer=Renderer(cfg.env_config().camera))


def _work(chunk: int) -> ChunkResult:
    cfg = _WORKER["cfg"]
    t0 = time.perf_counter()
    try:
        arrays = rollout_chunk(cfg, chunk, _WORKER["expert"], _WORKER["renderer"], _WORKER["progress"])
    except Exception as exc:
        raise RuntimeError(f"chunk {chunk} (episodes {list(cfg.chunk_episodes(chunk))}): "
                           f"{type(exc).__name__}: {exc}") from exc
    return write_chunk(Path(cfg.output) / chunk_name(chunk), arrays, cfg, chunk, time.perf_counter() - t0)


# --------------------------------------------------------------------------- orchestrator


@dataclass
class GenerateSummary:
    """One ``generate`` call.

    Attributes:
        output: the dataset folder.
        chunks_done_before: chunks found complete at the start (resumed).
        new: chunks written by this call.
        frames: frames written by this call.
        failures: of those, frames with a failed label (``valid = False``).
        elapsed_s: wall time of this call, worker start-up included [s].
        total_frames: frames in the whole dataset after this call.
        total_failures: failed labels in the whole dataset.
    """

    output: Path
    chunks_done_before: int
    new: list[ChunkResult]
    frames: int
    failures: int
    elapsed_s: float
    total_frames: int
    total_failures: int

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else math.nan


def generate(cfg: GenerateConfig) -> GenerateSummary:
    """Generate (or finish) the dataset of ``cfg`` in ``cfg.output``; see the module docstring."""
    t0 = time.perf_counter()
    with dataset_folder(cfg) as (out, done):
        pending = [c for c in range(cfg.n_chunks) if c not in set(done)]
        expected = sum(len(cfg.chunk_episodes(c)) for c in pending) * cfg.steps
        new = _run(cfg, pending, expected)
        total_frames = total_failures = 0
        for c in range(cfg.n_chunks):
            with open_chunk(out / chunk_name(c)) as f:
                total_frames += int(f.attrs["n_frames"])
                total_failures += int(f.attrs["failures"])
    return GenerateSummary(out, len(done), new, sum(r.frames for r in new), sum(r.failures for r in new),
                           time.perf_counter() - t0, total_frames, total_failures)


def _run(cfg: GenerateConfig, pending: list[int], expected: int) -> list[ChunkResult]:
    from tqdm import tqdm

    if not pending:
        return []
    workers = min(cfg.workers, len(pending))
    # A shared frame counter only where local worker processes count into it.
    local_pool = cfg.backend == "local" and workers > 1
    counter = mp.get_context("spawn").Value("q", 0) if local_pool else None
    bar = tqdm(total=expected, unit="frame", desc=f"generate ({workers} worker{'s' * (workers > 1)}, {cfg.backend})",
               disable=not cfg.progress, smoothing=0.1)
    results: list[ChunkResult] = []
    try:
        if workers == 1 and cfg.backend == "local":
            # In-process: no spawn start-up (a few seconds of imports) for small runs; what the
            # worker initialiser sets (torch threads, the worker state) is undone afterwards.
            with in_process(_init_worker, (cfg, None), _WORKER.clear):
                _WORKER["progress"] = _Bar(bar)
                for c in pending:
                    results.append(_work(c))
                    bar.set_postfix(chunks=f"{len(results)}/{len(pending)}", failures=sum(r.failures for r in results))
        else:
            def on_result(chunk: int, result: ChunkResult) -> None:
                results.append(result)
                if cfg.backend == "ray":  # no shared counter across a cluster: count whole chunks
                    bar.update(result.frames)
                bar.set_postfix(chunks=f"{len(results)}/{len(pending)}", failures=sum(r.failures for r in results))

            def poll() -> None:
                if counter is not None:
                    bar.update(counter.value - bar.n)

            # A Ray worker has no shared counter: it gets None and counts nothing.
            run_tasks(_work, pending, init=_init_worker, init_args=(cfg, counter),
                      workers=workers, on_result=on_result, backend=cfg.backend, address=cfg.address or None,
                      poll=poll, what="chunk")
    finally:
        bar.close()
    return sorted(results, key=lambda r: r.chunk)
