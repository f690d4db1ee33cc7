"""The batched lane-keeping plant shared by the single and the vectorized environment.

``LaneKeepingCore`` holds ``n`` cars, each on its own road with its own scene, steps them
together and renders all of them in one :meth:`attclf.sim.render.Renderer.render` call.

The plant is :func:`attclf.dynamics.plant_step`, the same function the state-only rollouts
(:mod:`attclf.evaluation.rollout`) step: RK4 of eq. 12, then the car's physical limits (a
steering stop at ``|delta| = delta_max``, the speed held in ``[v_min, v_max]``);
``info["at_steering_stop"]`` says when the stop is reached. Actions are checked against the
action box, never clipped beyond 1e-6 (see :func:`check_actions`).

Optional imperfections (all off by default): first-order actuator lag on ``u``, Gaussian
process noise on ``(d, mu, v, delta)`` added to each step before the limits, Gaussian sensor
noise on the observed ``v`` and ``delta``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import torch

from attclf.dynamics import VehicleParams, plant_step
from attclf.errors import UserError
from attclf.road import MultiRoadCurvature, Road, RoadConfig
from attclf.sim.camera import CameraConfig
from attclf.sim.render import Renderer
from attclf.sim.scene import Scene, SceneConfig, draw_scene
from attclf.state import (
    CONTROL_DIM,
    DELTA,
    MU,
    OBSERVED,
    PLANT,
    SENSORS,
    STATE_DIM,
    D,
    InitialStateConfig,
    S,
)

ACTION_TOL = 1e-6
_ROAD_CACHE: OrderedDict[tuple, Road] = OrderedDict()
_ROAD_CACHE_SIZE = 128


def cached_road(seed: int, config: RoadConfig) -> Road:
    """``Road.random(seed, config)``, memoised: the same seed gives the same object, so its
    render field is built once and ``info["road"]`` compares equal across identical resets."""
    key = (seed, config)
    road = _ROAD_CACHE.get(key)
    if road is None:
        road = _ROAD_CACHE[key] = Road.random(seed, config)
        if len(_ROAD_CACHE) > _ROAD_CACHE_SIZE:
            _ROAD_CACHE.popitem(last=False)
    else:
        _ROAD_CACHE.move_to_end(key)
    return road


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

    @property
    def action_high(self) -> np.ndarray:
        return np.array([self.vehicle.u_a_max, self.vehicle.u_omega_max])


def check_actions(u, n: int, high: np.ndarray) -> np.ndarray:
    """Validate actions ``(n, 2)`` against the box ``[-high, high]``; returns float64 ``(n, 2)``.

    Values within ``ACTION_TOL`` outside the box (float round-off) are moved onto it; anything
    else raises ``ValueError`` naming the value.
    """
    arr = np.asarray(u, dtype=np.float64)
    if arr.shape != (n, CONTROL_DIM):
        want = f"({CONTROL_DIM},)" if n == 1 else f"({n}, {CONTROL_DIM})"
        raise ValueError(f"action must have shape {want} (u_a [m/s^2], u_omega [rad/s]), got shape "
                         f"{tuple(np.shape(u))}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action must be finite, got {arr.tolist()}")
    over = np.abs(arr) > high + ACTION_TOL
    if over.any():
        i, j = np.argwhere(over)[0]
        name = ("u_a", "u_omega")[j]
        raise ValueError(f"action {name} = {float(arr[i, j])!r} is outside the action box [-{high[j]}, {high[j]}]"
                         + (f" (car {i})" if n > 1 else ""))
    return np.clip(arr, -high, high)


class ResetOptionError(UserError, ValueError):
    """A reset option that names no start on the road (out of range, not finite, wrong type)."""


_START = ("s", "d", "mu", "v", "delta")
_OPTIONS = {"road", "road_seed", "scene", "scene_seed", "state", *_START}


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ResetOptionError(f"reset option {name} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ResetOptionError(f"reset option {name} must be finite, got {value!r}")
    return x


def _seed(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ResetOptionError(f"reset option {name} must be a non-negative int, got {value!r}")
    return int(value)


def check_start(x: np.ndarray, road: Road, vehicle: VehicleParams) -> None:
    """Raise :class:`ResetOptionError` unless ``x = (s, d, mu, v, delta)`` is a start on ``road``:
    ``0 <= s < length``, ``|d| <= width / 2``, ``|mu| < pi / 2``, ``v`` in ``[v_min, v_max]``,
    ``|delta| <= delta_max`` and ``1 - d kappa(s)`` above the curvilinear margin."""
    s, d, mu, v, delta = (float(a) for a in x)
    half = 0.5 * road.width
    checks = (("s", s, 0 <= s < road.length, f"in [0, {road.length:g}) m (the road's length)"),
              ("d", d, abs(d) <= half, f"within the road, |d| <= {half:g} m"),
              ("mu", mu, abs(mu) < math.pi / 2, "in (-pi/2, pi/2) rad (facing along the road)"),
              ("v", v, vehicle.v_min <= v <= vehicle.v_max, f"in [{vehicle.v_min:g}, {vehicle.v_max:g}] m/s"),
              ("delta", delta, abs(delta) <= vehicle.delta_max, f"within |delta| <= {vehicle.delta_max:g} rad"))
    for name, value, ok, want in checks:
        if not ok:
            raise ResetOptionError(f"reset: start {name} = {value!r} must be {want}")
    margin = 1 - d * float(road.kappa_np(s))
    if margin < vehicle.singularity_margin:
        raise ResetOptionError(f"reset: start d = {d!r} at s = {s!r} puts the car at the road's centre of curvature "
                               f"(1 - d kappa = {margin:.3g} < {vehicle.singularity_margin})")


class LaneKeepingCore:
    """``n`` cars with their roads, scenes, states and random streams.

    The renderer is built on the first :meth:`images` call (or passed in), so that building an
    environment runs no torch work (a process that forks workers afterwards stays fork-safe).

    Attributes:
        x: states ``(n, 5)`` float64 ``(s, d, mu, v, delta)``.
        u_applied: controls acting on the plant ``(n, 2)`` (differs from the command under lag).
        roads, scenes: per car.
        road_seeds: per car, the seed its road was drawn from (``-1``: passed as an option).
        steps, interventions: per-car counters.
    """

    def __init__(self, n: int, config: EnvConfig = EnvConfig(), renderer: Renderer | None = None) -> None:
        if n < 1:
            raise ValueError(f"need at least one car, got {n}")
        self.n, self.config = n, config
        self._renderer = renderer
        self.x = np.zeros((n, STATE_DIM))
        self.u_applied = np.zeros((n, CONTROL_DIM))
        self.roads: list[Road | None] = [None] * n
        self.road_seeds = np.full(n, -1, dtype=np.int64)
        self.scenes: list[Scene | None] = [None] * n
        self.scene_info: list[dict] = [{}] * n
        self.rngs = [np.random.default_rng() for _ in range(n)]
        self.steps = np.zeros(n, dtype=np.int64)
        self.interventions = np.zeros(n, dtype=np.int64)
        self.at_stop = np.zeros(n, dtype=bool)
        self.sensed = np.zeros((n, len(SENSORS)))
        self.high = config.action_high

    @property
    def renderer(self) -> Renderer | None:
        """The camera renderer (``None`` when ``config.render`` is off), built on first use."""
        if self._renderer is None and self.config.render:
            self._renderer = Renderer(self.config.camera)
        return self._renderer

    # -- episodes ---------------------------------------------------------------------------

    def reset_car(self, i: int, rng: np.random.Generator, options: dict | None = None) -> None:
        """Start car ``i``'s episode; ``options`` may fix ``road``, ``road_seed``, ``scene``,
        ``scene_seed``, ``state`` (full ``x``) or any of ``s, d, mu, v, delta``.

        Raises :class:`ResetOptionError` (one line, naming the option) for an unknown option or
        a start that is not on the road (see :func:`check_start`)."""
        c, opts = self.config, dict(options or {})
        unknown = set(opts) - _OPTIONS
        if unknown:
            raise ResetOptionError(f"unknown reset options {sorted(unknown)}; known: {sorted(_OPTIONS)}")
        if "state" in opts and set(opts) & set(_START):
            raise ResetOptionError(f"reset option state fixes the whole start; drop {sorted(set(opts) & set(_START))}")
        for name in ("road_seed", "scene_seed"):
            if name in opts:
                _seed(name, opts[name])
        if opts.get("road") is not None and not isinstance(opts["road"], Road):
            raise ResetOptionError(f"reset option road must be an attclf.road.Road, got {type(opts['road']).__name__}")
        if opts.get("scene") is not None and not isinstance(opts["scene"], Scene):
            raise ResetOptionError(f"reset option scene must be an attclf.sim.scene.Scene, got "
                                   f"{type(opts['scene']).__name__}")
        fixed = {name: _number(name, opts[name]) for name in _START if name in opts}
        if "state" in opts:
            try:
                x = np.asarray(opts["state"], dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                x = np.zeros(0)
            if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
                raise ResetOptionError(f"reset option state must be 5 finite numbers (s, d, mu, v, delta), got "
                                       f"{opts['state']!r}")
        road_seed = int(opts.get("road_seed", rng.integers(2**31)))
        scene_seed = int(opts.get("scene_seed", rng.integers(2**31)))
        given = opts.get("road")
        road = given if given is not None else cached_road(road_seed, c.road)
        if "state" not in opts:
            x = c.initial.sample(rng)
            for k, name in enumerate(_START):
                if name in fixed:
                    x[k] = fixed[name]
        check_start(x, road, c.vehicle)
        heading = float(road.centerline_np(x[S])[2])
        scene = opts.get("scene") or draw_scene(scene_seed, road, c.scene, heading=heading)
        # Nothing of car i changes before its new start is known to be valid.
        self.rngs[i] = rng
        self.roads[i], self.scenes[i], self.x[i] = road, scene, x
        self.road_seeds[i] = -1 if given is not None else road_seed
        self.scene_info[i] = scene.describe()
        self.u_applied[i] = 0.0
        self.steps[i] = 0
        self.interventions[i] = 0
        self.at_stop[i] = False
        self._sense(np.array([i]))

    # -- stepping ---------------------------------------------------------------------------

    def step(self, u: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply validated controls ``u (n, 2)`` to the cars in ``active`` (default all).

        Returns ``(reward, terminated, intervened)``, each ``(n,)``.
        """
        c, vp = self.config, self.config.vehicle
        idx = np.arange(self.n) if active is None else np.flatnonzero(active)
        if idx.size == 0:
            zeros = np.zeros(self.n, dtype=bool)
            return np.zeros(self.n), zeros, zeros.copy()
        if c.actuator_lag > 0:
            alpha = 1 - math.exp(-c.dt / c.actuator_lag)
            self.u_applied[idx] += alpha * (u[idx] - self.u_applied[idx])
        else:
            self.u_applied[idx] = u[idx]
        xs = torch.as_tensor(self.x[idx])
        us = torch.as_tensor(self.u_applied[idx])
        kappa_fn = MultiRoadCurvature([self.roads[i] for i in idx])
        noise = None
        if any(c.process_noise):
            draws = np.zeros((idx.size, STATE_DIM))
            for k, i in enumerate(idx):
                draws[k, 1:] = self.rngs[i].normal(0.0, 1.0, 4) * np.asarray(c.process_noise)
            noise = torch.as_tensor(draws)
        x_new = plant_step(xs, us, c.dt, kappa_fn, vp, noise=noise).numpy()
        # plant_step holds delta at the stop: a held value sits exactly on it.
        self.at_stop[idx] = np.abs(x_new[:, DELTA]) >= vp.delta_max
        self.x[idx] = x_new
        self.steps[idx] += 1
        half = 0.5 * c.road.width
        off = np.zeros(self.n, dtype=bool)
        off[idx] = np.abs(self.x[idx, D]) > half
        intervened = np.zeros(self.n, dtype=bool)
        if c.intervention and off.any():
            # The safety driver puts the car back on the lane centre, aligned, wheel straight.
            self.x[off, D] = 0.0
            self.x[off, MU] = 0.0
            self.x[off, DELTA] = 0.0
            self.u_applied[off] = 0.0
            self.interventions[off] += 1
            intervened, off = off, np.zeros(self.n, dtype=bool)
        reward = np.zeros(self.n)
        reward[idx] = 1.0 - (np.clip(self.x[idx, D], -half, half) / half) ** 2
        self._sense(idx)
        return reward, off, intervened

    def _sense(self, idx: np.ndarray) -> None:
        sv, sd = self.config.sensor_noise
        for i in idx:
            noise = self.rngs[i].normal(0.0, 1.0, 2) * (sv, sd) if (sv or sd) else np.zeros(2)
            self.sensed[i] = self.x[i, PLANT.take(SENSORS)] + noise

    # -- observations -----------------------------------------------------------------------

    def kappa(self) -> np.ndarray:
        return np.array([float(self._road(i).kappa_np(x[S])) for i, x in enumerate(self.x)])

    def _road(self, i: int) -> Road:
        road = self.roads[i]
        if road is None:
            raise RuntimeError(f"car {i} has no road yet: reset it first")
        return road

    def states(self, kappa: np.ndarray) -> np.ndarray:
        """Observed ``(d, mu, v, delta, kappa)`` ``(n, 5)`` float32 (``v, delta`` with sensor noise)."""
        out = np.empty((self.n, len(OBSERVED)), dtype=np.float32)
        out[:, OBSERVED.take(("d", "mu"))] = self.x[:, [D, MU]]
        out[:, OBSERVED.take(SENSORS)] = self.sensed
        out[:, OBSERVED.index("kappa")] = kappa
        return out

    def images(self) -> np.ndarray:
        H, W = self.config.camera.height, self.config.camera.width
        if self.renderer is None:
            return np.zeros((self.n, H, W, 3), dtype=np.uint8)
        x = torch.as_tensor(self.x)
        frames = torch.as_tensor(self.steps, dtype=torch.float32)
        scenes = [s for s in self.scenes if s is not None]
        if len(scenes) != self.n:
            raise RuntimeError("a car has no scene yet: reset every car first")
        roads = [self._road(i) for i in range(self.n)]
        return self.renderer.render(roads, scenes, x[:, S], x[:, D], x[:, MU], frames).numpy()

    def info(self, i: int, kappa: float, road: bool = False) -> dict:
        """Ground truth of car ``i``; the road by its seed (``road_seed``, ``-1`` when it was
        passed as an option), the :class:`~attclf.road.Road` itself under ``"road"`` only with
        ``road=True`` (its geometry pickles to about 0.8 MB)."""
        x = self.x[i]
        r = self._road(i)
        X, Y, psi = (float(a) for a in r.to_world_np(x[S], x[D], x[MU]))
        out = {"s": float(x[S]), "x": x.copy(), "kappa": kappa, "world_pose": np.array([X, Y, psi]),
               "t": float(self.steps[i] * self.config.dt), "step": int(self.steps[i]),
               "interventions": int(self.interventions[i]), "u_applied": self.u_applied[i].copy(),
               "at_steering_stop": bool(self.at_stop[i]), "scene": dict(self.scene_info[i]),
               "road_seed": int(self.road_seeds[i])}
        if road:
            out["road"] = r
        return out
