"""The held-out evaluation suite: which episodes, how long, in which scenario.

Episode ``i`` of a suite has seed ``e = suite.seed + i``: ``LaneKeepingEnv.reset(seed=e)`` with
road seed and scene seed ``e`` (the convention of data generation, ``attclf.data``), so that one
seed fixes the road ``Road.random(e)``, the scene and the initial pose ``(s0, d0, mu0, v0)``, and
every controller drives exactly the same episodes whether or not the camera is rendered.
Training data uses seeds in ``[0, HELDOUT_SEED)``; the default suite starts at ``HELDOUT_SEED``
(the one boundary, :data:`attclf.data.schema.EVAL_SEED_START`, which data generation enforces),
so no suite road or scene is a training one.

The ``obstacles`` scenario is the normal one with static obstacles on every road
(:data:`OBSTACLES`, drawn from the episode seed): a collision ends the episode, and the records
gain the obstacle metrics of :mod:`attclf.evaluation.metrics`.
"""

from __future__ import annotations

import dataclasses
import platform
import sys
from dataclasses import dataclass
from typing import Literal, get_args

from attclf.data.schema import EVAL_SEED_START as HELDOUT_SEED
from attclf.sim.config import EnvConfig
from attclf.sim.obstacles import ObstacleConfig
from attclf.state import InitialStateConfig

Scenario = Literal["normal", "sun-glare", "imperfect", "obstacles"]
SCENARIOS: tuple[str, ...] = get_args(Scenario)

# Plant imperfections of the "imperfect" scenario: a steering/throttle lag, small process
# noise on (d, mu, v, delta) and sensor noise on (v, delta). Not from the paper (its real car
# has no stated values); chosen as "clearly there, not dominant" and fixed so results compare.
IMPERFECT = dict(actuator_lag=0.1, process_noise=(0.005, 0.002, 0.02, 0.002), sensor_noise=(0.05, 0.005))
# The obstacles of the "obstacles" scenario: the default draw (two parked cars, vans or cones
# per road, 0.8-1.6 m into the lane), fixed here so results compare.
OBSTACLES = ObstacleConfig()


@dataclass(frozen=True)
class SuiteConfig:
    """A fixed, named suite of held-out closed-loop episodes.

    Attributes:
        name: the suite's name, stored in the results (change it when you change the suite).
        episodes: number of episodes; episode i uses seed ``seed + i``.
        seed: seed of the first episode (training uses seeds from 0 upward).
        steps: control steps per episode (intervention mode: every episode runs all of them).
        dt: control period [s]; a controller with its own period (the NMPC's ``dt``) must match.
        scenario: normal (random scenes), sun-glare (every scene with the low sun ahead, snow,
            bloom), imperfect (random scenes plus actuator lag, process and sensor noise),
            obstacles (random scenes plus :data:`OBSTACLES`).
        d0_max: initial lateral offset drawn in [-d0_max, d0_max] [m].
        mu0_max: initial heading error drawn in [-mu0_max, mu0_max] [rad].
        v0: mean initial speed [m/s] (drawn in v0 +- 0.5).
    """

    name: str = "heldout-v1"
    episodes: int = 100
    seed: int = HELDOUT_SEED
    steps: int = 300
    dt: float = 0.1
    scenario: Scenario = "normal"
    d0_max: float = 1.5
    mu0_max: float = 0.3
    v0: float = 8.0

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"SuiteConfig.name must be a non-empty string, got {self.name!r}")
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            raise ValueError(f"SuiteConfig.episodes must be an int >= 1 (an empty suite measures nothing), "
                             f"got {self.episodes!r}")
        if not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"SuiteConfig.steps must be an int >= 1, got {self.steps!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"SuiteConfig.seed must be an int >= 0, got {self.seed!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"SuiteConfig.scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        # EnvConfig checks the pose ranges against the lane and the speed range.
        self.env_config(render=False)

    @property
    def initial_state(self) -> InitialStateConfig:
        """The initial-state distribution of the episodes (the flat ``d0_max, mu0_max, v0``
        fields keep the flags and the results.json keys as they are)."""
        return InitialStateConfig(d0_max=self.d0_max, mu0_max=self.mu0_max, v0=self.v0)

    @property
    def obstacles(self) -> ObstacleConfig | None:
        """The obstacles on the suite's roads (``None``: none)."""
        return OBSTACLES if self.scenario == "obstacles" else None

    @property
    def seeds(self) -> list[int]:
        """Episode seeds ``seed, seed + 1, ..., seed + episodes - 1``."""
        return [self.seed + i for i in range(self.episodes)]

    @property
    def overlaps_training(self) -> bool:
        """Whether the suite's seeds may coincide with training episode seeds (0 upward)."""
        return self.seed < HELDOUT_SEED

    def env_config(self, render: bool) -> EnvConfig:
        """The environment of this suite; ``render=False`` for controllers that never look."""
        base = EnvConfig()
        kwargs: dict = dict(max_steps=self.steps, dt=self.dt, intervention=True, initial=self.initial_state, render=render)
        if self.scenario == "sun-glare":
            kwargs["scene"] = dataclasses.replace(base.scene, glare=True)
        elif self.scenario == "imperfect":
            kwargs.update(IMPERFECT)
        elif self.scenario == "obstacles":
            kwargs["obstacles"] = OBSTACLES
        return dataclasses.replace(base, **kwargs)

    def describe(self) -> dict:
        """The ``suite`` block of results.json (without versions)."""
        env = self.env_config(render=False)
        out = {"name": self.name, "episodes": self.episodes, "seed": self.seed, "seeds": f"seed + i, i < {self.episodes}",
               "steps": self.steps, "dt": env.dt, "scenario": self.scenario, "d0_max": self.d0_max,
               "mu0_max": self.mu0_max, "v0": self.v0, "lane_width": env.road.width}
        if env.obstacles is not None:  # absent otherwise: the other scenarios' resume keys stay as they are
            out["obstacles"] = dataclasses.asdict(env.obstacles)
        return out


def versions() -> dict[str, str | None]:
    """``{"attclf", "git", "torch", "python"}`` of the running code."""
    import torch

    from attclf.policies.checkpoint import code_version

    code = code_version()
    return {"attclf": code["attclf"], "git": code["git_commit"], "torch": torch.__version__,
            "python": platform.python_version() or sys.version.split()[0]}
