"""``attclf/LaneKeeping-v0``: one car, a front camera, a random road and scene per episode.

Observation, by ``obs_mode``:

* ``"dict"`` (default): ``Dict(image, state)``;
* ``"image"``: the ``(H, W, 3)`` uint8 front-camera frame alone (gymnasium's image wrappers,
  e.g. ``ResizeObservation`` and ``GrayscaleObservation``, apply);
* ``"state"``: ``(d, mu, v, delta, kappa)`` float32 [m, rad, m/s, rad, 1/m] alone (``v, delta``
  carry the optional sensor noise); no frame is rendered unless ``render_mode="rgb_array"``.

Action ``Box``: ``(u_a, u_omega)`` within ``[-u_a_max, u_a_max] x [-u_omega_max, u_omega_max]``
[m/s^2, rad/s]; out-of-box (beyond 1e-6), NaN and wrongly shaped actions raise ``ValueError``.

``info`` is the ground truth: ``s``, ``x`` (full state), ``kappa``, ``world_pose``
``(X, Y, psi)``, ``t``, ``step``, ``interventions``, ``u_applied``, ``at_steering_stop``,
``scene`` (factors and parameters) and ``road_seed`` (the road is
``attclf.sim.core.cached_road(road_seed, config.road)``; ``-1`` when it was passed as a reset
option). With ``road_in_info=True`` it also holds ``road``, the :class:`attclf.road.Road`
(geometry, about 0.8 MB pickled; the NMPC expert's preview needs it); :attr:`LaneKeepingEnv.road`
is the current road either way.

Reward ``1 - (d / (w/2))^2``. Termination when ``|d| > w/2`` (the car left the lane), unless
``intervention`` mode is on; truncation after ``max_steps``. Stepping before the first
:meth:`~LaneKeepingEnv.reset` or after the episode ended raises :class:`ResetNeeded`.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded as _GymResetNeeded

from attclf.errors import UserError
from attclf.road import Road
from attclf.sim.core import EnvConfig, LaneKeepingCore, check_actions

OBS_MODES = ("dict", "image", "state")


class ResetNeeded(UserError, _GymResetNeeded):
    """``step`` called before ``reset`` or after the episode ended."""


def make_config(config: EnvConfig | None, overrides: dict) -> EnvConfig:
    """``config`` (default :class:`EnvConfig`) with keyword overrides of its top-level fields."""
    config = config or EnvConfig()
    if overrides:
        names = {f.name for f in dataclasses.fields(EnvConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown environment arguments {unknown}; EnvConfig fields are {sorted(names)}")
        config = dataclasses.replace(config, **overrides)
    return config


def check_obs_mode(obs_mode: str) -> str:
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
    return obs_mode


def observation_space(config: EnvConfig, obs_mode: str = "dict") -> spaces.Space:
    """The observation space of one car in ``obs_mode``."""
    H, W = config.camera.height, config.camera.width
    vp = config.vehicle
    lo = np.array([-10.0, -math.pi, vp.v_min - 10.0, -math.pi / 2, -10.0], dtype=np.float32)
    hi = np.array([10.0, math.pi, vp.v_max + 10.0, math.pi / 2, 10.0], dtype=np.float32)
    image, state = spaces.Box(0, 255, (H, W, 3), dtype=np.uint8), spaces.Box(lo, hi, dtype=np.float32)
    return {"dict": spaces.Dict({"image": image, "state": state}), "image": image,
            "state": state}[check_obs_mode(obs_mode)]


def select(obs_mode: str, image, state):
    """The observation of ``obs_mode`` from the frame(s) and the state vector(s)."""
    return {"dict": lambda: {"image": image, "state": state}, "image": lambda: image, "state": lambda: state}[obs_mode]()


def action_space(config: EnvConfig) -> spaces.Box:
    high = config.action_high.astype(np.float32)
    return spaces.Box(-high, high, dtype=np.float32)


class LaneKeepingEnv(gym.Env):
    """Single-car lane keeping with a camera (see the module docstring).

    Args:
        config: the environment config; keyword overrides of its top-level fields are
            accepted too (``gym.make("attclf/LaneKeeping-v0", intervention=True)``).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns the last frame).
        obs_mode: ``"dict"``, ``"image"`` or ``"state"``.
        road_in_info: put the :class:`~attclf.road.Road` into ``info["road"]``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, obs_mode: str = "dict",
                 road_in_info: bool = False, **overrides) -> None:
        config = make_config(config, overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self.obs_mode = check_obs_mode(obs_mode)
        self.road_in_info = bool(road_in_info)
        self.observation_space = observation_space(config, obs_mode)
        self.action_space = action_space(config)
        self.core = LaneKeepingCore(1, config)
        self._last_image: np.ndarray | None = None
        self._needs_reset = True

    @property
    def road(self) -> Road | None:
        """The current episode's road (``None`` before the first reset)."""
        return self.core.roads[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset_car(0, np.random.default_rng(self.np_random.integers(2**63)), options)
        self._needs_reset = False
        return self._observe()

    def step(self, action):
        if self._needs_reset:
            raise ResetNeeded("LaneKeepingEnv.step before reset: call reset() first" if self.core.roads[0] is None
                              else "LaneKeepingEnv.step after the episode ended (terminated or truncated): call reset()")
        if np.shape(action) != (2,):
            raise ValueError(f"action must have shape (2,) (u_a [m/s^2], u_omega [rad/s]), got shape {np.shape(action)}")
        u = check_actions(np.asarray(action, dtype=np.float64)[None], 1, self.config.action_high)
        reward, ended, _ = self.core.step(u)
        obs, info = self._observe()
        terminated = bool(ended[0])
        truncated = bool(self.core.steps[0] >= self.config.max_steps) and not terminated
        self._needs_reset = terminated or truncated
        return obs, float(reward[0]), terminated, truncated, info

    def render(self):
        """The last frame ``(H, W, 3)`` uint8 in ``"rgb_array"`` mode; ``None`` without a render mode."""
        return self._last_image if self.render_mode == "rgb_array" else None

    def _observe(self):
        kappa = self.core.kappa()
        image = None
        if self.obs_mode != "state" or self.render_mode == "rgb_array":
            image = self.core.images()[0]
        self._last_image = image
        obs = select(self.obs_mode, image, self.core.states(kappa)[0])
        return obs, self.core.info(0, float(kappa[0]), road=self.road_in_info)
