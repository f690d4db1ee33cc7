"""Guided dataset generation (paper Sec. 5.1): perturbed rollouts labelled by the NMPC expert.

The unit of work is a *chunk*: ``episodes_per_chunk`` consecutive episodes driven side by side
in one :class:`~attclf.sim.core.LaneKeepingCore` (so one renderer call draws all their frames)
and written together as ``chunk-NNNNNN.h5``. A chunk is written to ``*.h5.<pid>.tmp``, flushed,
fsynced and then renamed into place, so a chunk file either exists complete or not at all; a
restart skips chunks whose file exists and discards ``*.tmp`` leftovers. A chunk's content is
a function of the config and the chunk index alone (not of the worker or of what ran before),
so an interrupted and resumed run gives the same frames as an uninterrupted one.
"""

from __future__ import annotations

import copy
import dataclasses
import fcntl
import json
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from attclf.control.base import Observation
from attclf.control.nmpc import NMPCController, NMPCCounters
from attclf.data.config import RESUME_MAY_CHANGE, RUN_ONLY, GenerateConfig
from attclf.data.schema import (
    CHUNK_GLOB,
    FALLBACKS,
    FORMAT_VERSION,
    MANIFEST,
    TMP_SUFFIX,
    DatasetError,
    chunk_name,
    open_chunk,
    read_manifest,
    write_json_atomic,
)
from attclf.dynamics import STATE_DIM, VehicleParams
from attclf.evaluation.backend import run_tasks
from attclf.sim.core import LaneKeepingCore
from attclf.sim.render import Renderer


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


@dataclass
class ChunkResult:
    """What one chunk produced (also stored in its file's attributes).

    Attributes:
        chunk: chunk index.
        episodes: episodes in it.
        frames: frames in it.
        failures: frames whose label did not converge (``valid = False``).
        terminated: episodes that ended early because the car left the road.
        elapsed_s: wall time of the rollout and the write [s].
    """

    chunk: int
    episodes: int
    frames: int
    failures: int
    terminated: int
    elapsed_s: float


def rollout_chunk(cfg: GenerateConfig, chunk: int, expert: NMPCController, renderer: Renderer | None = None,
                  progress: Any = None) -> dict[str, Any]:
    """Drive the episodes of ``chunk`` side by side; label every frame with the expert.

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
    ec = cfg.env_config()
    eps = list(cfg.chunk_episodes(chunk))
    n = len(eps)
    core = LaneKeepingCore(n, ec, renderer=renderer)
    experts = _clones(expert, n)
    seeds = [cfg.seed + e for e in eps]
    dist_rngs = []
    for i, seed in enumerate(seeds):
        # Road and scene seeds are the episode seed itself, so training roads and scenes are
        # exactly those with seeds below EVAL_SEED_START.
        core.reset_car(i, np.random.default_rng([seed, 0]), {"road_seed": seed, "scene_seed": seed})
        dist_rngs.append(np.random.default_rng([seed, 1]))
    dc, high = cfg.disturbance, ec.action_high
    noise_std = np.asarray(dc.noise_std)
    amp = np.array([dc.u_a_amp, dc.u_omega_amp])
    left = np.zeros(n, dtype=np.int64)       # steps left of the running disturbance
    offset = np.zeros((n, 2))
    alive = np.ones(n, dtype=bool)
    terminated = np.zeros(n, dtype=bool)
    rec: list[dict[str, list]] = [{k: [] for k in ("image", "state", "control", "action", "valid", "disturbed", "step",
                                                   "success", "return_status", "fallback", "iterations", "solve_ms")}
                                  for _ in range(n)]
    for t in range(cfg.steps):
        kappa = core.kappa()
        images = core.images()
        actions = np.zeros((n, 2))
        for i in np.flatnonzero(alive):
            x = core.x[i].copy()
            obs = Observation(state=x, kappa=float(kappa[i]), image=None, road=core.roads[i], t=t * ec.dt)
            u = experts[i].act(obs)
            st = experts[i].last_status
            rng = dist_rngs[i]
            if left[i] == 0 and t >= dc.warmup and rng.random() < dc.p_start:
                left[i] = rng.integers(dc.duration[0], dc.duration[1] + 1)
                offset[i] = rng.uniform(-1.0, 1.0, 2) * amp
            disturbed = left[i] > 0
            a = u + rng.normal(0.0, 1.0, 2) * noise_std + (offset[i] if disturbed else 0.0)
            # The executed action is ours to choose; keeping it in the action box is part of
            # the disturbance's definition (the label u is never altered).
            a = np.clip(a, -high, high)
            left[i] = max(left[i] - 1, 0)
            actions[i] = a
            r = rec[i]
            r["image"].append(images[i].transpose(2, 0, 1))
            r["state"].append(np.r_[x, kappa[i]])
            r["control"].append(u)
            r["action"].append(a)
            r["valid"].append(bool(st.success and st.fallback == "none"))
            r["disturbed"].append(bool(disturbed))
            r["step"].append(t)
            r["success"].append(bool(st.success))
            r["return_status"].append(st.return_status)
            r["fallback"].append(FALLBACKS.index(st.fallback))
            r["iterations"].append(st.iterations)
            r["solve_ms"].append(st.solve_ms)
        if progress is not None:
            progress.add(int(alive.sum()))
        if t == cfg.steps - 1:
            break
        _, off, _ = core.step(actions, active=alive)
        terminated |= off
        alive &= ~off
        if not alive.any():
            break
    lengths = np.array([len(r["step"]) for r in rec], dtype=np.int64)
    # arrays, but the return-status texts stay a list of str
    cat: dict[str, Any] = {k: np.concatenate([np.asarray(r[k]) for r in rec]) if k != "return_status"
           else [s for r in rec for s in r[k]] for k in rec[0]}
    out: dict[str, Any] = {
        "image": np.ascontiguousarray(cat["image"], dtype=np.uint8),
        "state": cat["state"].astype(np.float32).reshape(-1, STATE_DIM + 1),
        "control": cat["control"].astype(np.float32).reshape(-1, 2),
        "action": cat["action"].astype(np.float32).reshape(-1, 2),
        "valid": cat["valid"].astype(bool), "disturbed": cat["disturbed"].astype(bool),
        "episode": np.repeat(np.asarray(eps, dtype=np.int64), lengths),
        "step": cat["step"].astype(np.int64),
        "status/success": cat["success"].astype(bool), "status/return_status": cat["return_status"],
        "status/fallback": cat["fallback"].astype(np.uint8), "status/iterations": cat["iterations"].astype(np.int32),
        "status/solve_ms": cat["solve_ms"].astype(np.float32),
        "episodes/id": np.asarray(eps, dtype=np.int64), "episodes/seed": np.asarray(seeds, dtype=np.int64),
        "episodes/start": np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64),
        "episodes/length": lengths, "episodes/terminated": terminated,
        "episodes/failures": np.array([len(r["valid"]) - sum(r["valid"]) for r in rec], dtype=np.int64),
        "episodes/scene": [json.dumps(s, sort_keys=True, default=_jsonable) for s in core.scene_info],
    }
    return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"cannot store {type(v).__name__} in the scene record")


def write_chunk(path: Path, arrays: dict[str, Any], cfg: GenerateConfig, chunk: int, elapsed_s: float) -> ChunkResult:
    """Write one chunk atomically: ``path.tmp``, flush, fsync, rename to ``path``."""
    # A name of its own per process: an orphaned worker of a killed run can never write into
    # the file the resumed run is writing (both would commit identical content anyway).
    tmp = path.with_name(f"{path.name}.{os.getpid()}{TMP_SUFFIX}")
    n = int(arrays["state"].shape[0])
    comp: dict[str, Any] = {"compression": cfg.compression}
    if cfg.compression == "gzip":
        comp["compression_opts"] = cfg.compression_level
    str_dt = h5py.string_dtype()
    with h5py.File(tmp, "w") as f:
        for key, value in arrays.items():
            if key in ("status/return_status", "episodes/scene"):
                f.create_dataset(key, data=np.array(value, dtype=object), dtype=str_dt)
            elif key == "image":
                # fletcher32 checksums every chunk: a flipped byte is an error, not a wrong pixel.
                f.create_dataset(key, data=value, chunks=(min(cfg.image_chunk, n), *value.shape[1:]),
                                 fletcher32=True, **comp)
            else:
                f.create_dataset(key, data=value, fletcher32=True, compression="gzip", compression_opts=4)
        failures = int(n - arrays["valid"].sum())
        terminated = int(arrays["episodes/terminated"].sum())
        f.attrs.update({"format_version": FORMAT_VERSION, "chunk": chunk, "n_frames": n,
                        "n_episodes": len(arrays["episodes/id"]), "failures": failures, "terminated": terminated,
                        "state_fields": json.dumps(["s", "d", "mu", "v", "delta", "kappa"]),
                        "fallbacks": json.dumps(list(FALLBACKS)), "elapsed_s": elapsed_s,
                        "config": json.dumps({k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_ONLY},
                                             sort_keys=True)})
        # Written last: a reader that finds it knows every dataset above is whole.
        f.attrs["complete"] = True
        f.flush()
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return ChunkResult(chunk, len(arrays["episodes/id"]), n, failures, terminated, elapsed_s)


# ------------------------------------------------------------------------------ workers

_WORKER: dict[str, Any] = {}


class _Counter:
    """``add(n)`` onto a shared integer (a ``multiprocessing.Value``, or nothing when None);
    also where a worker notices that its parent was killed, and stops instead of finishing
    orphaned work."""

    def __init__(self, value: Any = None) -> None:
        self.value = value
        self.parent = os.getppid()

    def add(self, n: int) -> None:
        if os.getppid() != self.parent:
            os._exit(1)
        if self.value is None:
            return
        with self.value.get_lock():
            self.value.value += n


def _init_worker(cfg: GenerateConfig, counter: Any) -> None:
    import torch

    # One thread per process: small per-frame work, and the processes already fill the cores.
    torch.set_num_threads(1)
    _WORKER.update(cfg=cfg, progress=_Counter(counter), expert=NMPCController(cfg.nmpc, VehicleParams()),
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


def _comparable(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in RESUME_MAY_CHANGE}


def _check_or_write_manifest(cfg: GenerateConfig, out: Path) -> None:
    # tuples -> lists, as stored; how the run is executed is not part of the dataset
    mine = json.loads(json.dumps({k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_ONLY}))
    if (out / MANIFEST).exists():
        theirs = read_manifest(out)["config"]
        diff = sorted(k for k in set(_comparable(mine)) | set(_comparable(theirs)) if mine.get(k) != theirs.get(k))
        if diff:
            raise DatasetError(f"{out / MANIFEST}: the folder holds a dataset made with another config (fields "
                               f"{diff} differ); choose another --output or the same settings to resume")
        return
    write_json_atomic(out / MANIFEST, {"format_version": FORMAT_VERSION, "config": mine, "n_chunks": cfg.n_chunks,
                                       "episodes": cfg.episodes, "chunk_glob": CHUNK_GLOB})


def generate(cfg: GenerateConfig) -> GenerateSummary:
    """Generate (or finish) the dataset of ``cfg`` in ``cfg.output``; see the module docstring."""
    t0 = time.perf_counter()
    out = Path(cfg.output)
    existing = next((p for p in (out, *out.parents) if p.exists()), Path("."))
    if not existing.is_dir():
        raise DatasetError(f"--output {cfg.output!r}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise DatasetError(f"--output {cfg.output!r}: {existing} is not writable")
    out.mkdir(parents=True, exist_ok=True)
    lock = open(out / ".lock", "w")  # noqa: SIM115 - the flock lives as long as this handle, closed in `finally`
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        lock.close()
        raise DatasetError(f"{out}: another `attclf generate` is writing this folder") from exc
    try:
        _check_or_write_manifest(cfg, out)
        for stale in out.glob("*" + TMP_SUFFIX):
            stale.unlink()  # a chunk of a killed run: redone from scratch below
        done = []
        for c in range(cfg.n_chunks):
            path = out / chunk_name(c)
            if path.exists():
                open_chunk(path).close()  # a complete-named but unreadable file is an error, not redone silently
                done.append(c)
        pending = [c for c in range(cfg.n_chunks) if c not in set(done)]
        expected = sum(len(cfg.chunk_episodes(c)) for c in pending) * cfg.steps
        new = _run(cfg, pending, expected)
        total_frames = total_failures = 0
        for c in range(cfg.n_chunks):
            with open_chunk(out / chunk_name(c)) as f:
                total_frames += int(f.attrs["n_frames"])
                total_failures += int(f.attrs["failures"])
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
    return GenerateSummary(out, len(done), new, sum(r.frames for r in new), sum(r.failures for r in new),
                           time.perf_counter() - t0, total_frames, total_failures)


def _run(cfg: GenerateConfig, pending: list[int], expected: int) -> list[ChunkResult]:
    from tqdm import tqdm

    if not pending:
        return []
    workers = min(cfg.workers, len(pending))
    counter = mp.get_context("spawn").Value("q", 0)
    bar = tqdm(total=expected, unit="frame", desc=f"generate ({workers} worker{'s' * (workers > 1)}, {cfg.backend})",
               disable=not cfg.progress, smoothing=0.1)
    results: list[ChunkResult] = []
    try:
        if workers == 1 and cfg.backend == "local":
            # In-process: no spawn start-up (a few seconds of imports) for small runs.
            _init_worker(cfg, counter)

            class _Bar(_Counter):
                def add(self, n: int) -> None:
                    bar.update(n)

            _WORKER["progress"] = _Bar()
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
                if cfg.backend == "local":
                    bar.update(counter.value - bar.n)

            # A Ray worker has no shared counter: it gets None and counts nothing.
            run_tasks(_work, pending, init=_init_worker, init_args=(cfg, counter if cfg.backend == "local" else None),
                      workers=workers, on_result=on_result, backend=cfg.backend, address=cfg.address or None,
                      poll=poll, what="chunk")
    finally:
        bar.close()
    return sorted(results, key=lambda r: r.chunk)
