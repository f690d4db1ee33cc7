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

Optional static obstacles (``EnvConfig.obstacles``, off by default): each reset draws them from
the scene seed (:func:`attclf.sim.obstacles.draw_obstacles`), the renderer draws them among the
scene's objects, and a step whose car footprint overlaps one (:func:`~attclf.sim.obstacles.collides`,
tested before any intervention puts the car back) ends the episode and counts a collision.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
import torch

from attclf.dynamics import plant_step
from attclf.road import MultiRoadCurvature, Road, RoadConfig
from attclf.sim.config import EnvConfig
from attclf.sim.inputs import (
    _OBSTACLE_OPTION,
    _OPTIONS,
    _START,
    ResetOptionError,
    _number,
    _seed,
    check_options,
    check_start,
)
from attclf.sim.obstacles import (
    Obstacles,
    contact,
    draw_obstacles,
    relative,
    with_obstacles,
)
from attclf.sim.render import Renderer
from attclf.sim.scene import Scene, draw_scene
from attclf.state import (
    CONTROL_DIM,
    DELTA,
    MU,
    OBSERVED,
    PLANT,
    SENSORS,
    STATE_DIM,
    D,
    S,
)

# The reward is the sum of these terms; info["reward_terms"] holds each by name.
# centering: 1 - (d / (w/2))^2, with d clipped to the lane (1 on the centre line, 0 at its edge).
REWARD_TERMS = ("centering",)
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
        obstacles: per car, its road's obstacles (none without ``config.obstacles``).
        collided, collisions: per car, whether the last step collided, and the episode's count.
        clearance: per car, the footprint's distance to the nearest obstacle after the last
            step (:func:`~attclf.sim.obstacles.clearance`) [m]; ``inf`` without obstacles.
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
        # Reward terms of the last step, one column per REWARD_TERMS name.
        self.reward_terms = np.zeros((n, len(REWARD_TERMS)))
        self.obstacles: list[Obstacles] = [Obstacles.none()] * n
        self.collided = np.zeros(n, dtype=bool)
        self.collisions = np.zeros(n, dtype=np.int64)
        self.clearance = np.full(n, np.inf)
        self._pool: dict[int, Road] = {}

    @property
    def renderer(self) -> Renderer | None:
        """The camera renderer (``None`` when ``config.render`` is off), built on first use."""
        if self._renderer is None and self.config.render:
            self._renderer = Renderer(self.config.camera)
        return self._renderer

    # -- episodes ---------------------------------------------------------------------------

    def reset_car(self, i: int, rng: np.random.Generator, options: dict | None = None) -> None:
        """Start car ``i``'s episode; ``options`` may fix ``road``, ``road_seed``, ``scene``,
        ``scene_seed``, ``state`` (full ``x``), any of ``s, d, mu, v, delta`` and, with
        ``config.obstacles``, ``obstacles`` (an :class:`~attclf.sim.obstacles.Obstacles` in
        place of the seed's draw).

        Raises :class:`ResetOptionError` (one line, naming the option) for an unknown option or
        a start that is not on the road (see :func:`check_start`)."""
        c = self.config
        opts = check_options(options, _OPTIONS | ({_OBSTACLE_OPTION} if c.obstacles is not None else set()))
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
        if opts.get("obstacles") is not None and not isinstance(opts["obstacles"], Obstacles):
            raise ResetOptionError(f"reset option obstacles must be an attclf.sim.obstacles.Obstacles, got "
                                   f"{type(opts['obstacles']).__name__}")
        fixed = {name: _number(name, opts[name]) for name in _START if name in opts}
        if "state" in opts:
            try:
                x = np.asarray(opts["state"], dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                x = np.zeros(0)
            if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
                raise ResetOptionError(f"reset option state must be 5 finite numbers (s, d, mu, v, delta), got "
                                       f"{opts['state']!r}")
        if "road_seed" in opts:
            road_seed = int(opts["road_seed"])
        elif c.road_pool:
            road_seed = c.road_pool_seed + int(rng.integers(c.road_pool))
        else:
            road_seed = int(rng.integers(2**31))
        scene_seed = int(opts.get("scene_seed", rng.integers(2**31)))
        given = opts.get("road")
        road = given if given is not None else self._road_of_seed(road_seed)
        if "state" not in opts:
            x = c.initial.sample(rng)
            for k, name in enumerate(_START):
                if name in fixed:
                    x[k] = fixed[name]
        check_start(x, road, c.vehicle)
        heading = float(road.centerline_np(x[S])[2])
        scene = opts.get("scene") or draw_scene(scene_seed, road, c.scene, heading=heading)
        obstacles = opts.get("obstacles")
        if obstacles is None:
            obstacles = Obstacles.none() if c.obstacles is None else draw_obstacles(scene_seed, road, c.obstacles)
        scene = with_obstacles(scene, obstacles, road)
        # Nothing of car i changes before its new start is known to be valid.
        self.rngs[i] = rng
        self.roads[i], self.scenes[i], self.x[i] = road, scene, x
        self.road_seeds[i] = -1 if given is not None else road_seed
        self.scene_info[i] = scene.describe()
        self.u_applied[i] = 0.0
        self.steps[i] = 0
        self.interventions[i] = 0
        self.at_stop[i] = False
        self.reward_terms[i] = 0.0
        self.obstacles[i], self.collided[i], self.collisions[i] = obstacles, False, 0
        self.clearance[i] = contact(x, obstacles)[1]
        self._sense(np.array([i]))

    def _road_of_seed(self, seed: int) -> Road:
        road = self._pool.get(seed)
        if road is None:
            road = cached_road(seed, self.config.road)
            pool = self.config.road_pool
            if pool and 0 <= seed - self.config.road_pool_seed < pool:
                self._pool[seed] = road  # held here, so the road and its field outlive the LRU
        return road

    # -- stepping ---------------------------------------------------------------------------

    def physical(self, u: np.ndarray) -> np.ndarray:
        """Checked actions ``(n, 2)`` of the action space in physical units [m/s^2, rad/s]."""
        return u * self.high if self.config.normalize_actions else u

    def step(self, u: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply validated controls ``u (n, 2)`` to the cars in ``active`` (default all).

        Returns ``(reward, terminated, intervened)``, each ``(n,)``; ``terminated``: the car
        left the lane (without intervention mode) or collided.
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
        self.collided[:] = False
        if c.obstacles is not None:
            # Where the car went, before a safety driver could move it: a hit is a hit.
            for i in idx:
                self.collided[i], self.clearance[i] = contact(self.x[i], self.obstacles[i])
            self.collisions += self.collided
            off &= ~self.collided  # the episode ends there: nobody puts a crashed car back
        intervened = np.zeros(self.n, dtype=bool)
        if c.intervention and off.any():
            # The safety driver puts the car back on the lane centre, aligned, wheel straight.
            self.x[off, D] = 0.0
            self.x[off, MU] = 0.0
            self.x[off, DELTA] = 0.0
            self.u_applied[off] = 0.0
            self.interventions[off] += 1
            intervened, off = off, np.zeros(self.n, dtype=bool)
        self.reward_terms[idx, 0] = 1.0 - (np.clip(self.x[idx, D], -half, half) / half) ** 2
        reward = np.zeros(self.n)
        reward[idx] = self.reward_terms[idx].sum(axis=1)
        self._sense(idx)
        return reward, off | self.collided, intervened

    def _sense(self, idx: np.ndarray) -> None:
        sv, sd = self.config.sensor_noise
        for i in idx:
            noise = self.rngs[i].normal(0.0, 1.0, 2) * (sv, sd) if (sv or sd) else np.zeros(2)
            self.sensed[i] = self.x[i, PLANT.take(SENSORS)] + noise

    # -- observations -----------------------------------------------------------------------

    def kappa(self) -> np.ndarray:
        return np.array([float(self._road_of(i).kappa_np(x[S])) for i, x in enumerate(self.x)])

    def _road_of(self, i: int) -> Road:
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
        roads = [self._road_of(i) for i in range(self.n)]
        return self.renderer.render(roads, scenes, x[:, S], x[:, D], x[:, MU], frames).numpy()

    def info(self, i: int, kappa: float, road: bool = False) -> dict:
        """Ground truth of car ``i``; the road by its seed (``road_seed``, ``-1`` when it was
        passed as an option), the :class:`~attclf.road.Road` itself under ``"road"`` only with
        ``road=True`` (its geometry pickles to about 0.8 MB)."""
        x = self.x[i]
        r = self._road_of(i)
        X, Y, psi = (float(a) for a in r.to_world_np(x[S], x[D], x[MU]))
        out = {"s": float(x[S]), "x": x.copy(), "kappa": kappa, "world_pose": np.array([X, Y, psi]),
               "t": float(self.steps[i] * self.config.dt), "step": int(self.steps[i]),
               "interventions": int(self.interventions[i]), "u_applied": self.u_applied[i].copy(),
               "at_steering_stop": bool(self.at_stop[i]), "scene": dict(self.scene_info[i]),
               "road_seed": int(self.road_seeds[i]),
               "reward_terms": {name: float(r) for name, r in zip(REWARD_TERMS, self.reward_terms[i])}}
        if self.config.obstacles is not None:
            out.update(obstacles=relative(self.obstacles[i], x), obstacle_truths=self.obstacles[i].truths.copy(),
                       collision=bool(self.collided[i]), collisions=int(self.collisions[i]),
                       clearance=float(self.clearance[i]))
        if road:
            out["road"] = r
        return out
