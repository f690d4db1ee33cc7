"""Perception frames: camera frames rendered without the expert, labelled with the true state.

``attclf generate --kind perception`` draws ``roads`` roads and scenes from the driving data's
distributions and, on each, ``frames_per_road`` car poses drawn independently across the road
(:class:`~attclf.data.config.PerceptionDataConfig`); all poses of a chunk are rendered in a few
batched renderer calls. A road is stored as one episode of the expert data's chunk format
(``docs/dataset_schema.md``, "Perception frames"), written by the expert data's
:func:`~attclf.data.generation.write_chunk` (atomic, fletcher32-checksummed) under its manifest,
so splits, resumption and readers are shared. ``control`` is NaN and ``valid`` False on every
frame (no expert label); ``lane/*`` records per frame what of the lane the scene shows.

:func:`load_frames` reads the single frames of one split of either kind into memory, with
:func:`lane_visibility` per frame, for the perception stage (:mod:`attclf.training.perception`)
and its scores.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attclf.data.config import PerceptionDataConfig
from attclf.data.schema import (
    DatasetError,
    chunk_name,
    episode_table,
    open_chunk,
    read_manifest,
    split_of,
)
from attclf.road import Road
from attclf.sim.core import cached_road
from attclf.sim.render import Renderer
from attclf.sim.scene import draw_scene

#: Shoulder colours closer to the asphalt's than this (Euclidean, linear RGB) show no lane edge.
SHOULDER_CONTRAST_MIN = 0.05

#: Per-frame lane records of a perception chunk (bool), in this order.
LANE_FIELDS: tuple[str, ...] = ("lane/visible", "lane/edge_line", "lane/center_line", "lane/shoulder_contrast")


def lane_visibility(values: dict[str, Any]) -> dict[str, bool]:
    """What of the lane a scene shows, from its parameters (:meth:`Scene.describe`'s values).

    ``edge_line``: the edge lines are drawn (``edge_alpha > 0``); ``center_line``: a centre line
    is drawn (solid, dashed, double or faded); ``shoulder_contrast``: the shoulder's colour
    differs from the asphalt's by at least :data:`SHOULDER_CONTRAST_MIN`; ``visible``: an edge
    or a centre line is drawn (without either, the lane's position shows only through the
    shoulder, if at all).
    """
    edge = float(values["edge_alpha"]) > 0.0
    center = float(values["center_alpha"]) > 0.0
    gap = math.dist(tuple(values["shoulder_rgb"]), tuple(values["asphalt_rgb"]))
    return {"visible": edge or center, "edge_line": edge, "center_line": center,
            "shoulder_contrast": gap >= SHOULDER_CONTRAST_MIN}


def scene_lane(record: bytes | str) -> dict[str, bool]:
    """:func:`lane_visibility` of an episode's stored scene record (the JSON of the episode
    table's ``scene`` column, as h5py returns it: bytes or str)."""
    return lane_visibility(json.loads(record.decode() if isinstance(record, bytes) else str(record)))


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"cannot store {type(v).__name__} in the scene record")


def _poses(cfg: PerceptionDataConfig, road: Road, rng: np.random.Generator) -> np.ndarray:
    """``(frames_per_road, 5)`` poses ``(s, d, mu, v, delta)`` drawn uniformly from the ranges."""
    n = cfg.frames_per_road
    s = rng.uniform(cfg.s_margin, road.length - cfg.s_margin, n)
    d = rng.uniform(-cfg.d_max, cfg.d_max, n)
    # Keep 1 - d kappa >= 0.1, away from the road's centre of curvature on the tightest bends.
    kappa = road.kappa_np(s)
    d = np.clip(d, -0.9 / np.maximum(np.abs(kappa), 1e-9), 0.9 / np.maximum(np.abs(kappa), 1e-9))
    mu = rng.uniform(-cfg.mu_max, cfg.mu_max, n)
    v = rng.uniform(*cfg.v_range, n)
    delta = rng.uniform(-cfg.delta_max, cfg.delta_max, n)
    return np.stack([s, d, mu, v, delta], axis=1)


def render_chunk(cfg: PerceptionDataConfig, chunk: int, renderer: Renderer | None = None) -> dict[str, Any]:
    """The frames and labels of chunk ``chunk`` (a function of ``cfg`` and ``chunk`` alone).

    Returns the arrays of the expert data's chunk format (``control`` NaN, ``valid`` False,
    ``status/*`` empty records) plus :data:`LANE_FIELDS`; episode-major, one episode per road.
    """
    ec = cfg.env_config()
    renderer = renderer or Renderer(ec.camera)
    roads = list(cfg.chunk_episodes(chunk))
    seeds = [cfg.seed + r for r in roads]
    images, states, lanes, scenes_json, steps = [], [], [], [], []
    for seed in seeds:
        road = cached_road(seed, ec.road)
        x = _poses(cfg, road, np.random.default_rng([seed, 2]))
        heading = float(road.centerline_np(x[0, 0])[2])
        scene = draw_scene(seed, road, ec.scene, heading=heading)
        if cfg.p_unmarked and np.random.default_rng([seed, 3]).uniform() < cfg.p_unmarked:
            scene = scene.without_lines()
        info = scene.describe()
        lane = lane_visibility(info)
        kappa = road.kappa_np(x[:, 0])
        for lo in range(0, len(x), cfg.render_batch):
            sl = slice(lo, lo + cfg.render_batch)
            b = len(x[sl])
            # The frame counter seeds the sensor noise: a distinct one per pose.
            frame = torch.arange(lo, lo + b, dtype=torch.float32)
            img = renderer.render([road] * b, [scene] * b, torch.from_numpy(x[sl, 0]), torch.from_numpy(x[sl, 1]),
                                  torch.from_numpy(x[sl, 2]), frame)
            images.append(img.numpy().transpose(0, 3, 1, 2))
        states.append(np.column_stack([x, kappa]))
        lanes.append(np.tile([lane[k.split("/", 1)[1]] for k in LANE_FIELDS], (len(x), 1)))
        scenes_json.append(json.dumps(info, sort_keys=True, default=_jsonable))
        steps.append(np.arange(len(x)))
    n_per = cfg.frames_per_road
    n = n_per * len(roads)
    lane_arr = np.concatenate(lanes).astype(bool)
    out: dict[str, Any] = {
        "image": np.ascontiguousarray(np.concatenate(images), dtype=np.uint8),
        "state": np.concatenate(states).astype(np.float32),
        "control": np.full((n, 2), np.nan, dtype=np.float32),
        "action": np.full((n, 2), np.nan, dtype=np.float32),
        "valid": np.zeros(n, dtype=bool), "disturbed": np.zeros(n, dtype=bool),
        "episode": np.repeat(np.asarray(roads, dtype=np.int64), n_per),
        "step": np.concatenate(steps).astype(np.int64),
        "status/success": np.zeros(n, dtype=bool), "status/return_status": ["no_expert"] * n,
        "status/fallback": np.zeros(n, dtype=np.uint8), "status/iterations": np.zeros(n, dtype=np.int32),
        "status/solve_ms": np.zeros(n, dtype=np.float32),
        "episodes/id": np.asarray(roads, dtype=np.int64), "episodes/seed": np.asarray(seeds, dtype=np.int64),
        "episodes/start": np.arange(len(roads), dtype=np.int64) * n_per,
        "episodes/length": np.full(len(roads), n_per, dtype=np.int64),
        "episodes/terminated": np.zeros(len(roads), dtype=bool),
        "episodes/failures": np.zeros(len(roads), dtype=np.int64),
        "episodes/scene": scenes_json,
    }
    for j, key in enumerate(LANE_FIELDS):
        out[key] = lane_arr[:, j].copy()
    return out


# ------------------------------------------------------------------------------ workers

_WORKER: dict[str, Any] = {}


def _init_worker(cfg: PerceptionDataConfig) -> None:
    torch.set_num_threads(1)
    _WORKER.update(cfg=cfg, renderer=Renderer(cfg.env_config().camera))


def _work(chunk: int) -> Any:
    from attclf.data.generation import write_chunk

    cfg = _WORKER["cfg"]
    t0 = time.perf_counter()
    try:
        arrays = render_chunk(cfg, chunk, _WORKER["renderer"])
    except Exception as exc:
        raise RuntimeError(f"perception chunk {chunk} (roads {list(cfg.chunk_episodes(chunk))}): "
                           f"{type(exc).__name__}: {exc}") from exc
    return write_chunk(Path(cfg.output) / chunk_name(chunk), arrays, cfg, chunk, time.perf_counter() - t0)


@dataclass
class PerceptionSummary:
    """One ``generate --kind perception`` call: the folder, chunks found done, chunks and
    frames written, wall time [s], and frames in the whole dataset."""

    output: Path
    chunks_done_before: int
    chunks_new: int
    frames: int
    elapsed_s: float
    total_frames: int

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else math.nan


def generate_perception(cfg: PerceptionDataConfig) -> PerceptionSummary:
    """Render (or finish) the perception frames of ``cfg`` in ``cfg.output``; resumable: chunks
    whose file exists are kept, leftovers of a killed run are discarded."""
    from attclf.data.folder import dataset_folder
    from attclf.workers import run_tasks

    t0 = time.perf_counter()
    with dataset_folder(cfg) as (out, done):
        pending = [c for c in range(cfg.n_chunks) if c not in set(done)]
        results: list[Any] = []
        workers = min(cfg.workers, len(pending))
        if pending and workers == 1 and cfg.backend == "local":
            _init_worker(cfg)
            results = [_work(c) for c in pending]
        elif pending:
            run_tasks(_work, pending, init=_init_worker, init_args=(cfg,), workers=workers,
                      on_result=lambda _c, r: results.append(r), backend=cfg.backend,
                      address=cfg.address or None, what="perception chunk")
        total = 0
        for c in range(cfg.n_chunks):
            with open_chunk(out / chunk_name(c)) as f:
                total += int(f.attrs["n_frames"])
    return PerceptionSummary(out, len(done), len(results), sum(r.frames for r in results),
                             time.perf_counter() - t0, total)


# ------------------------------------------------------------------------------ reading


@dataclass
class FrameSet:
    """Single frames of one split, in memory.

    Attributes:
        image: ``(N, 3, H, W)`` uint8.
        state: ``(N, 6)`` float32 ``(s, d, mu, v, delta, kappa)`` [m, m, rad, m/s, rad, 1/m].
        lane_visible: ``(N,)`` bool, :func:`lane_visibility`'s ``visible`` of the frame's scene.
        road: ``(N,)`` int64, the episode (road) id of each frame.
        edge_line: ``(N,)`` bool, :func:`lane_visibility`'s ``edge_line`` (the scene draws edge
            lines; without them the lane's outer edge shows only as the asphalt's edge, 0.25 m
            beyond, and the stage reads such roads far coarser, docs/policies.md).
    """

    image: torch.Tensor
    state: torch.Tensor
    lane_visible: torch.Tensor
    road: torch.Tensor
    edge_line: torch.Tensor

    def __len__(self) -> int:
        return int(self.image.shape[0])

    @staticmethod
    def concat(sets: list[FrameSet]) -> FrameSet:
        return FrameSet(*(torch.cat([getattr(s, k) for s in sets]) for k in ("image", "state", "lane_visible", "road",
                                                                             "edge_line")))


def dataset_kind(folder: str | os.PathLike) -> str:
    """``perception`` or ``expert``: which generator wrote the dataset folder."""
    return str(read_manifest(Path(folder))["config"].get("kind", "expert"))


def load_frames(folder: str | os.PathLike, split: str, every: int = 1) -> FrameSet:
    """Every ``every``-th frame of the episodes of ``split`` (``train``, ``val``, ``test`` or
    ``all``) of a dataset folder of either kind, with each frame's lane visibility from its
    episode's scene record (whether it draws a lane line, and edge lines)."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    shares = tuple(manifest["config"]["split"])
    parts: list[FrameSet] = []
    for c in range(int(manifest["n_chunks"])):
        path = folder / chunk_name(c)
        if not path.exists():
            raise DatasetError(f"{folder}: incomplete dataset, {path.name} missing; rerun `attclf generate` "
                               "with the same settings to finish")
        with open_chunk(path) as f:
            table = episode_table(f)
            keep = [split == "all" or split_of(int(seed), shares) == split for seed in table["seed"]]
            if not any(keep):
                continue
            # One read of the whole file: decompressing its image chunks once is cheaper than
            # one read per episode.
            images, states = f["image"][()], f["state"][()]
            for ok, start, length, scene, eid in zip(keep, table["start"], table["length"], table["scene"],
                                                     table["id"]):
                if not ok:
                    continue
                rows = slice(int(start), int(start) + int(length), every)
                image, state = images[rows], states[rows]
                if not np.isfinite(state).all():
                    raise DatasetError(f"{path}: non-finite state in episode {int(eid)}")
                lane = scene_lane(scene)
                n = image.shape[0]
                parts.append(FrameSet(torch.from_numpy(np.ascontiguousarray(image)), torch.from_numpy(state.copy()),
                                      torch.full((n,), lane["visible"], dtype=torch.bool),
                                      torch.full((n,), int(eid), dtype=torch.int64),
                                      torch.full((n,), lane["edge_line"], dtype=torch.bool)))
    if not parts:
        raise DatasetError(f"{folder}: no frames in split {split!r}")
    return FrameSet.concat(parts)
