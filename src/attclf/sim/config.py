"""The lane-keeping environment's configuration (:class:`EnvConfig`), shared by the single and
the vectorized environment, the batched core, data generation and the evaluation suite."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from attclf.dynamics import VehicleParams
from attclf.road import RoadConfig
from attclf.sim.camera import CameraConfig
from attclf.sim.inputs import SEED_LIMIT
from attclf.sim.obstacles import ObstacleConfig
from attclf.sim.scene import SceneConfig
from attclf.state import CONTROL_DIM, InitialStateConfig

__all__ = ["EnvConfig"]


@dataclass(frozen=True)
class EnvConfig:
    """Lane-keeping environment.

    Attributes:
        camera: front camera (image size, field of view, mounting).
        scene: scene randomization and scenarios (e.g. ``scene.glare``).
        road: how roads are drawn.
        vehicle: vehicle geometry and bounds (the action box is ``|u_a| <= u_a_max``,
            ``|u_omega| <= u_omega_max``).
        dt: control period [s].
        max_steps: episode length before truncation.
        intervention: instead of ending the episode when the car leaves the lane, put it
            back on the lane centre (d = mu = delta = 0) and count an intervention.
        initial: the distribution of the initial state ``(s, d, mu, v, delta)``.
        render: render camera images (off: ``image`` is all zeros, for state-only runs).
        actuator_lag: time constant of a first-order lag on both controls [s]; 0 = none.
        process_noise: std of Gaussian noise added to ``(d, mu, v, delta)`` each step
            [m, rad, m/s, rad].
        sensor_noise: std of Gaussian noise on the observed ``(v, delta)`` [m/s, rad].
        normalize_actions: the action box is ``[-1, 1]^2``, scaled to the physical box
            ``[-u_a_max, u_a_max] x [-u_omega_max, u_omega_max]`` before the plant
            (``info["u_applied"]`` stays physical).
        road_pool: 0: every reset without a ``road``/``road_seed`` option draws a new road
            (seed in ``[0, 2**31)`` from the car's stream). ``N > 0``: it draws one of the
            ``N`` roads with seeds ``road_pool_seed .. road_pool_seed + N - 1``; each is built
            on first use and kept with its render field for the environment's lifetime, so
            later resets onto it skip the road's and the field's construction.
        road_pool_seed: first road seed of the pool.
        obstacles: static obstacles drawn per reset from the scene seed (``None``: none, and
            ``info`` has no obstacle keys); a collision ends the episode, intervention mode or not.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    road: RoadConfig = field(default_factory=RoadConfig)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    dt: float = 0.1
    max_steps: int = 300
    intervention: bool = False
    initial: InitialStateConfig = field(default_factory=InitialStateConfig)
    render: bool = True
    actuator_lag: float = 0.0
    process_noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    sensor_noise: tuple[float, float] = (0.0, 0.0)
    normalize_actions: bool = False
    road_pool: int = 0
    road_pool_seed: int = 0
    obstacles: ObstacleConfig | None = None

    def __post_init__(self) -> None:
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"EnvConfig.dt must be positive, got {self.dt!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"EnvConfig.max_steps must be a positive int, got {self.max_steps!r}")
        try:
            self.initial.check(self.road.width, self.vehicle.v_min, self.vehicle.v_max, self.road.length)
        except ValueError as exc:
            raise ValueError(f"EnvConfig.initial: {exc}") from None
        if not (self.actuator_lag >= 0 and math.isfinite(self.actuator_lag)):
            raise ValueError(f"EnvConfig.actuator_lag must be >= 0, got {self.actuator_lag!r}")
        for name, n in (("process_noise", 4), ("sensor_noise", 2)):
            val = getattr(self, name)
            if len(val) != n or any(not (x >= 0 and math.isfinite(x)) for x in val):
                raise ValueError(f"EnvConfig.{name} must be {n} non-negative stds, got {val!r}")
        if not isinstance(self.normalize_actions, bool):
            raise ValueError(f"EnvConfig.normalize_actions must be a bool, got {self.normalize_actions!r}")
        for name in ("road_pool", "road_pool_seed"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 0:
                raise ValueError(f"EnvConfig.{name} must be a non-negative int, got {val!r}")
        if self.road_pool_seed + self.road_pool > SEED_LIMIT:
            raise ValueError(f"EnvConfig road pool seeds must stay below 2**63, got road_pool_seed "
                             f"{self.road_pool_seed} + road_pool {self.road_pool}")
        if self.obstacles is not None and not isinstance(self.obstacles, ObstacleConfig):
            raise ValueError(f"EnvConfig.obstacles must be an ObstacleConfig or None, got {self.obstacles!r}")

    @property
    def action_high(self) -> np.ndarray:
        """The physical action bound ``(u_a_max, u_omega_max)`` [m/s^2, rad/s]."""
        return np.array([self.vehicle.u_a_max, self.vehicle.u_omega_max])

    @property
    def action_box_high(self) -> np.ndarray:
        """The action space's upper bound: ``(1, 1)`` with ``normalize_actions``, else physical."""
        return np.ones(CONTROL_DIM) if self.normalize_actions else self.action_high
