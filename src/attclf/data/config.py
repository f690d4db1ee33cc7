"""Typed configuration of ``attclf generate`` and its presets."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from attclf.control.nmpc_config import NMPCConfig, avoiding_nmpc
from attclf.data.schema import EVAL_SEED_START, OBSTACLE_SLOTS
from attclf.dynamics import VehicleParams
from attclf.road import RoadConfig
from attclf.sim.camera import CameraConfig
from attclf.sim.config import EnvConfig
from attclf.sim.obstacles import ObstacleConfig
from attclf.sim.scene import SceneConfig
from attclf.state import InitialStateConfig


def _check_storage(cfg) -> None:
    """The checks a dataset config of either kind shares: split shares, compression, output
    folder, backend (``ValueError`` naming the config's class and the field)."""
    name = type(cfg).__name__
    if len(cfg.split) != 3 or min(cfg.split) < 0 or not math.isclose(sum(cfg.split), 1.0, abs_tol=1e-9):
        raise ValueError(f"{name}.split must be three shares >= 0 summing to 1, got {cfg.split!r}")
    if cfg.compression not in ("gzip", "lzf"):
        raise ValueError(f"{name}.compression must be 'gzip' or 'lzf', got {cfg.compression!r}")
    if not 1 <= cfg.compression_level <= 9:
        raise ValueError(f"{name}.compression_level must be in 1..9, got {cfg.compression_level!r}")
    if not cfg.output:
        raise ValueError(f"{name}.output must name a folder")
    if cfg.backend not in ("local", "ray"):
        raise ValueError(f"{name}.backend must be 'local' or 'ray', got {cfg.backend!r}")
    if cfg.address and cfg.backend != "ray":
        raise ValueError(f"{name}: --address {cfg.address!r} needs --backend ray")


@dataclass(frozen=True)
class DisturbanceConfig:
    """Disturbances injected into the executed action, so the data show recoveries.

    Every step the executed action is the expert's control plus Gaussian noise; now and then
    a *disturbance* starts: for a few steps a constant offset is added on top. The label is
    always the expert's control at the state reached, never the executed action.

    Attributes:
        p_start: probability per step that a disturbance starts (when none is running).
        duration: shortest and longest disturbance [steps], drawn uniformly.
        u_a_amp: largest acceleration offset of a disturbance [m/s^2], drawn uniformly in
            ``[-u_a_amp, u_a_amp]``.
        u_omega_amp: largest steering-rate offset of a disturbance [rad/s].
        noise_std: std of the per-step Gaussian noise on ``(u_a, u_omega)`` [m/s^2, rad/s].
        warmup: steps at the start of an episode without disturbance (the perturbed start
            already is one).
    """

    # Strong enough that the data cover the recoveries the evaluation starts from: with these
    # the demo data's mean |d| is about 0.11 m (p95 0.50 m), twice that of (0.04, (3, 10), 0.6).
    p_start: float = 0.1
    duration: tuple[int, int] = (5, 15)
    u_a_amp: float = 2.0
    u_omega_amp: float = 0.8
    noise_std: tuple[float, float] = (0.1, 0.03)
    warmup: int = 10

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_start <= 1.0:
            raise ValueError(f"DisturbanceConfig.p_start must be in [0, 1], got {self.p_start!r}")
        lo, hi = self.duration
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"DisturbanceConfig.duration must be integers 1 <= lo <= hi, got {self.duration!r}")
        for name in ("u_a_amp", "u_omega_amp"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"DisturbanceConfig.{name} must be >= 0, got {v!r}")
        if len(self.noise_std) != 2 or any(not (math.isfinite(s) and s >= 0) for s in self.noise_std):
            raise ValueError(f"DisturbanceConfig.noise_std must be two stds >= 0, got {self.noise_std!r}")
        if self.warmup < 0:
            raise ValueError(f"DisturbanceConfig.warmup must be >= 0, got {self.warmup!r}")


@dataclass(frozen=True)
class GenerateConfig:
    """Guided dataset generation (paper Sec. 5.1).

    Episode ``e`` (``0 <= e < episodes``) has seed ``seed + e``; its road is
    ``Road.random(seed + e)``, its scene ``draw_scene(seed + e, ...)``, its start and its
    disturbances come from the same seed. Training seeds must stay below 1_000_000
    (evaluation's seeds start there).

    Attributes:
        preset: the preset the other values started from (recorded in the manifest).
        output: dataset folder (manifest + one HDF5 file per chunk of episodes).
        episodes: number of episodes.
        steps: frames per episode (fewer when the car leaves the road).
        episodes_per_chunk: episodes driven together in one worker (one batched render) and
            committed together as one file; the unit of work and of resumption.
        workers: worker processes (each builds its own NMPC once).
        seed: seed of episode 0.
        height: camera image height [px].
        width: camera image width [px].
        d0_max: initial lateral offset drawn in ``[-d0_max, d0_max]`` [m].
        mu0_max: initial heading error drawn in ``[-mu0_max, mu0_max]`` [rad].
        v0: mean initial speed [m/s] (also the expert's target speed).
        v0_jitter: initial speed drawn in ``v0 +- v0_jitter`` [m/s].
        randomize_scene: draw random scenes (off: one fixed clear scene).
        split: expected shares of the train, val and test splits (by episode seed hash).
        compression: HDF5 filter of the image dataset (``gzip`` or ``lzf``).
        compression_level: gzip level (1-9; ignored by lzf).
        image_chunk: frames per HDF5 chunk of the image dataset (about one training window, so
            a shuffled window decompresses little it does not use).
        progress: show a tqdm progress bar.
        backend: ``local`` (a process pool of ``workers``) or ``ray`` (one Ray task per chunk).
        address: an existing Ray cluster (``--backend ray``); empty: a local one of ``workers`` CPUs.
        disturbance: injected action disturbances.
        nmpc: the expert (its ``dt`` is the control period of the simulation).
        obstacles: roads with obstacles (the evaluation suite's distribution,
            ``ObstacleConfig()``, on the training seeds), driven by the avoiding expert
            (:func:`~attclf.control.nmpc_config.avoiding_nmpc` of ``nmpc`` with
            :data:`~attclf.data.schema.OBSTACLE_SLOTS` slots); every frame also stores the
            obstacle slots relative to the car (``docs/dataset_schema.md``). Off, the field is
            left out of the stored config, so datasets without obstacles keep their identity.
    """

    preset: Literal["demo", "paper", "tiny"] = "demo"
    output: str = "data/demo"
    episodes: int = 100
    steps: int = 100
    episodes_per_chunk: int = 5
    workers: int = 2
    seed: int = 0
    height: int = 64
    width: int = 160
    d0_max: float = 1.5
    mu0_max: float = 0.3
    v0: float = 8.0
    v0_jitter: float = 0.5
    randomize_scene: bool = True
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    compression: Literal["gzip", "lzf"] = "gzip"
    compression_level: int = 1
    image_chunk: int = 16
    progress: bool = True
    backend: Literal["local", "ray"] = "local"
    address: str = ""
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    nmpc: NMPCConfig = field(default_factory=NMPCConfig)
    obstacles: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.obstacles, bool):
            raise ValueError(f"GenerateConfig.obstacles must be a bool, got {self.obstacles!r}")
        for name in ("episodes", "steps", "episodes_per_chunk", "workers", "image_chunk"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"GenerateConfig.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0 and self.seed + self.episodes <= EVAL_SEED_START):
            raise ValueError(f"GenerateConfig: episode seeds [{self.seed}, {self.seed + self.episodes}) must lie in "
                             f"[0, {EVAL_SEED_START}); seeds from {EVAL_SEED_START} up are evaluation's")
        if not math.isclose(self.nmpc.v_target, self.v0):
            raise ValueError(f"GenerateConfig: the expert's v_target {self.nmpc.v_target!r} differs from v0 {self.v0!r}")
        _check_storage(self)
        try:  # the pose ranges, speeds and camera, checked here rather than in a worker
            self.env_config()
        except ValueError as exc:
            raise ValueError(f"GenerateConfig: {exc}") from None

    def env_config(self) -> EnvConfig:
        """The simulator configuration of the dataset (never intervention mode: a car that
        leaves the road ends its episode, since a reset-to-centre jump would teach the LSTM
        nonsense)."""
        return EnvConfig(camera=CameraConfig(height=self.height, width=self.width),
                         scene=SceneConfig(randomize=self.randomize_scene), road=RoadConfig(),
                         vehicle=VehicleParams(), dt=self.nmpc.dt, max_steps=self.steps, intervention=False,
                         initial=self.initial_state, obstacles=ObstacleConfig() if self.obstacles else None)

    @property
    def expert(self) -> NMPCConfig:
        """The expert that labels the frames: ``nmpc``, or its avoiding form on obstacle roads."""
        return avoiding_nmpc(self.nmpc, OBSTACLE_SLOTS) if self.obstacles else self.nmpc

    @property
    def initial_state(self) -> InitialStateConfig:
        """The initial-state distribution of the episodes (the flat ``d0_max, mu0_max, v0,
        v0_jitter`` fields keep the flags and the manifest keys as they are)."""
        return InitialStateConfig(d0_max=self.d0_max, mu0_max=self.mu0_max, v0=self.v0, v0_jitter=self.v0_jitter)

    @property
    def n_chunks(self) -> int:
        return -(-self.episodes // self.episodes_per_chunk)

    def chunk_episodes(self, chunk: int) -> range:
        """Episode indices of chunk ``chunk``."""
        lo = chunk * self.episodes_per_chunk
        return range(lo, min(lo + self.episodes_per_chunk, self.episodes))


# Fields that may change between a run and its resumption without changing any frame.
RESUME_MAY_CHANGE = frozenset({"workers", "progress", "output", "preset", "backend", "address"})
# Fields of the run, not of the data: left out of the config stored in each chunk file.
RUN_ONLY = frozenset({"backend", "address"})


def demo_preset() -> GenerateConfig:
    """About 10k frames (100 episodes x 100 steps, 64 x 160 images) in a few minutes on 2 cores."""
    return GenerateConfig(preset="demo", output="data/demo", episodes=100, steps=100, episodes_per_chunk=5)


def paper_preset() -> GenerateConfig:
    """About 200k frames, the paper's scale: 700 episodes x 300 steps (30 s each), 200 x 320
    images (VISTA's size after resizing, what ``attclf train --preset paper`` expects)."""
    return GenerateConfig(preset="paper", output="data/paper", episodes=700, steps=300, episodes_per_chunk=5,
                          height=200, width=320, image_chunk=16)


def tiny_preset() -> GenerateConfig:
    """Seconds: 4 short episodes with small images, for tests and smoke runs."""
    return GenerateConfig(preset="tiny", output="data/tiny", episodes=4, steps=12, episodes_per_chunk=1, workers=1,
                          height=16, width=32, image_chunk=8)


PRESETS = {"demo": demo_preset, "paper": paper_preset, "tiny": tiny_preset}


# ------------------------------------------------------------------ perception frames


#: Seed of the first road of the perception frames: far from the driving data's seeds (which
#: start at 0), so no perception road is a road of the driving data's test split.
PERCEPTION_SEED = 500_000


@dataclass(frozen=True)
class PerceptionDataConfig:
    """Perception frames (``attclf generate --kind perception``): camera frames rendered
    without the expert, at car poses drawn independently across the road.

    Road ``r`` (``0 <= r < roads``) has seed ``seed + r``: its road is ``Road.random(seed + r)``
    and its scene ``draw_scene(seed + r, ...)``, the driving data's distributions (lighting,
    weather, season, markings, roadside objects, camera effects); its ``frames_per_road`` poses
    are drawn uniformly from the ranges below with the generator ``[seed + r, 2]``. A road is
    stored as one "episode" of the expert data's file format, so splits (by seed hash), chunks,
    checksums and resumption are the expert data's.

    Attributes:
        preset: the preset the other values started from.
        kind: always ``perception`` (recorded in the manifest, so readers tell the kinds apart).
        output: dataset folder.
        roads: roads (and scenes).
        frames_per_road: poses rendered per road.
        roads_per_chunk: roads per chunk file (the unit of work and resumption).
        workers: worker processes.
        seed: seed of road 0 (``seed + roads <= EVAL_SEED_START``).
        height, width: camera image size [px] (the driving data's, so one encoder reads both).
        d_max: lateral offset drawn in ``[-d_max, d_max]`` [m] (at most the road's half width).
        mu_max: heading error drawn in ``[-mu_max, mu_max]`` [rad].
        v_range: speed drawn in this interval [m/s] (labels only: the image does not show it).
        delta_max: steering angle drawn in ``[-delta_max, delta_max]`` [rad] (labels only).
        s_margin: poses keep this distance from both road ends [m].
        p_glare: probability of the sun-glare scene (the driving data's is 0).
        p_unmarked: probability that a road's scene is rendered without its edge and centre
            lines (:meth:`attclf.sim.scene.Scene.without_lines`, drawn with the generator
            ``[seed + r, 3]``), on top of the driving data's own share of such roads (~3.5 %:
            no edge lines 15 %, times no centre line 23 %). On such roads the estimator reads d
            from the asphalt's edge alone, which lies 0.25 m beyond an edge line's position
            (docs/policies.md, "Roads rendered without their lines", has what 0.1-0.3 do).
        render_batch: frames per renderer call.
        split, compression, compression_level, image_chunk, progress, backend, address:
            as :class:`GenerateConfig`.
    """

    preset: Literal["demo", "paper", "tiny"] = "demo"
    kind: Literal["perception"] = "perception"
    output: str = "data/demo-perception"
    roads: int = 150
    frames_per_road: int = 200
    roads_per_chunk: int = 10
    workers: int = 2
    seed: int = PERCEPTION_SEED
    height: int = 64
    width: int = 160
    d_max: float = 2.0
    mu_max: float = 0.35
    v_range: tuple[float, float] = (6.0, 10.0)
    delta_max: float = 0.3
    s_margin: float = 20.0
    p_glare: float = 0.0
    p_unmarked: float = 0.0
    render_batch: int = 250
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    compression: Literal["gzip", "lzf"] = "gzip"
    compression_level: int = 1
    image_chunk: int = 16
    progress: bool = True
    backend: Literal["local", "ray"] = "local"
    address: str = ""

    def __post_init__(self) -> None:
        for name in ("roads", "frames_per_road", "roads_per_chunk", "workers", "image_chunk", "render_batch"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"PerceptionDataConfig.{name} must be an integer >= 1, got {v!r}")
        if self.kind != "perception":
            raise ValueError(f"PerceptionDataConfig.kind must be 'perception', got {self.kind!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0 and self.seed + self.roads <= EVAL_SEED_START):
            raise ValueError(f"PerceptionDataConfig: road seeds [{self.seed}, {self.seed + self.roads}) must lie in "
                             f"[0, {EVAL_SEED_START}); seeds from {EVAL_SEED_START} up are evaluation's")
        vehicle, road = VehicleParams(), RoadConfig()
        if not (math.isfinite(self.d_max) and 0 <= self.d_max <= 0.5 * road.width):
            raise ValueError(f"PerceptionDataConfig.d_max must be in [0, {0.5 * road.width:g}] m (on the road), "
                             f"got {self.d_max!r}")
        if not (math.isfinite(self.mu_max) and 0 <= self.mu_max < 1.2):
            raise ValueError(f"PerceptionDataConfig.mu_max must be in [0, 1.2) rad, got {self.mu_max!r}")
        lo, hi = self.v_range
        if not (vehicle.v_min <= lo <= hi <= vehicle.v_max):
            raise ValueError(f"PerceptionDataConfig.v_range must lie in [{vehicle.v_min:g}, {vehicle.v_max:g}] m/s "
                             f"and be ordered, got {self.v_range!r}")
        if not (math.isfinite(self.delta_max) and 0 <= self.delta_max <= vehicle.delta_max):
            raise ValueError(f"PerceptionDataConfig.delta_max must be in [0, {vehicle.delta_max:g}] rad, "
                             f"got {self.delta_max!r}")
        if not (math.isfinite(self.s_margin) and 0 <= self.s_margin < 0.5 * road.length):
            raise ValueError(f"PerceptionDataConfig.s_margin must be in [0, {0.5 * road.length:g}) m, "
                             f"got {self.s_margin!r}")
        if not 0.0 <= self.p_glare <= 1.0:
            raise ValueError(f"PerceptionDataConfig.p_glare must be in [0, 1], got {self.p_glare!r}")
        if not (isinstance(self.p_unmarked, (int, float)) and 0.0 <= self.p_unmarked <= 1.0):
            raise ValueError(f"PerceptionDataConfig.p_unmarked must be in [0, 1], got {self.p_unmarked!r}")
        _check_storage(self)

    def env_config(self) -> EnvConfig:
        """The simulator configuration whose camera, road and scene distributions the frames use."""
        return EnvConfig(camera=CameraConfig(height=self.height, width=self.width),
                         scene=SceneConfig(randomize=True, p_glare=self.p_glare), road=RoadConfig(),
                         vehicle=VehicleParams())

    # The names the shared chunk and manifest machinery reads (attclf.data.generation).
    @property
    def episodes(self) -> int:
        return self.roads

    @property
    def episodes_per_chunk(self) -> int:
        return self.roads_per_chunk

    @property
    def steps(self) -> int:
        return self.frames_per_road

    @property
    def n_chunks(self) -> int:
        return -(-self.roads // self.roads_per_chunk)

    def chunk_episodes(self, chunk: int) -> range:
        """Road indices of chunk ``chunk``."""
        lo = chunk * self.roads_per_chunk
        return range(lo, min(lo + self.roads_per_chunk, self.roads))


def perception_demo_preset() -> PerceptionDataConfig:
    """30,000 frames (600 roads x 50 poses, 64 x 160) with poses within 1.75 m and 0.3 rad of
    the lane centre (the held-out suites start up to 1.5 m and 0.3 rad off). Building a road's
    field costs about as much as 200 renders, yet four times the roads and scenes cost no more
    wall time here than 200 poses per road, and the perception stage reads d finer on held-out
    roads (docs/policies.md, "The perception stage"). ``roads=150, frames_per_road=200,
    d_max=2.0, mu_max=0.35`` is the earlier preset."""
    return PerceptionDataConfig(preset="demo", output="data/demo-perception", roads=600, frames_per_road=50,
                                d_max=1.75, mu_max=0.3)


def perception_paper_preset() -> PerceptionDataConfig:
    """200,000 frames at the paper preset's 200 x 320 camera."""
    return PerceptionDataConfig(preset="paper", output="data/paper-perception", roads=2000, frames_per_road=100,
                                height=200, width=320)


def perception_tiny_preset() -> PerceptionDataConfig:
    """Seconds: 4 roads of 6 small frames, for tests."""
    return PerceptionDataConfig(preset="tiny", output="data/tiny-perception", roads=4, frames_per_road=6,
                                roads_per_chunk=2, workers=1, height=16, width=32, image_chunk=8, render_batch=5)


PERCEPTION_PRESETS = {"demo": perception_demo_preset, "paper": perception_paper_preset,
                      "tiny": perception_tiny_preset}
