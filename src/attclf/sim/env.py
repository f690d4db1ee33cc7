"""``attclf/LaneKeeping-v0``: one car, a front camera, a random road and scene per episode.

Observation, by ``obs_mode``:

* ``"dict"`` (default): ``Dict(image, state)``;
* ``"image"``: the ``(H, W, 3)`` uint8 front-camera frame alone (gymnasium's image wrappers,
  e.g. ``ResizeObservation`` and ``GrayscaleObservation``, apply);
* ``"state"``: ``(d, mu, v, delta, kappa)`` float32 [m, rad, m/s, rad, 1/m] alone (``v, delta``
  carry the optional sensor noise); no frame is rendered unless ``render_mode="rgb_array"``.

Action ``Box``: ``(u_a, u_omega)`` within ``[-u_a_max, u_a_max] x [-u_omega_max, u_omega_max]``
[m/s^2, rad/s], or ``[-1, 1]^2`` scaled to that box with ``normalize_actions=True``; out-of-box
(beyond 1e-6), NaN and wrongly shaped actions raise :class:`~attclf.sim.inputs.ActionError` (a
``ValueError``), one line.

``info`` is the ground truth: ``s``, ``x`` (full state), ``kappa``, ``world_pose``
``(X, Y, psi)``, ``t``, ``step``, ``interventions``, ``u_applied``, ``at_steering_stop``,
``scene`` (factors and parameters), ``reward_terms`` (each term of the reward by name) and
``road_seed`` (the road is
``attclf.sim.core.cached_road(road_seed, config.road)``; ``-1`` when it was passed as a reset
option). With ``road_in_info=True`` it also holds ``road``, the :class:`attclf.road.Road`
(geometry, about 0.8 MB pickled; the NMPC expert's preview needs it); :attr:`LaneKeepingEnv.road`
is the current road either way. With ``config.obstacles`` it also holds ``obstacles`` (``(K, 4)``
``(s_o - s, d_o - d, half_length, half_width)`` [m]: each obstacle relative to the car, in the
curvilinear frame), ``obstacle_truths`` (the same, not relative: ``(s_o, d_o, ...)``, what
:attr:`attclf.control.Observation.obstacles` carries), ``collision`` (this step),
``collisions`` (this episode) and ``clearance`` (the footprint's distance to the nearest
obstacle [m], :func:`attclf.sim.obstacles.clearance`).

Reward: the sum of :data:`~attclf.sim.core.REWARD_TERMS`, today the one term ``centering``,
``1 - (d / (w/2))^2``. Termination when ``|d| > w/2`` (the car left the lane), unless
``intervention`` mode is on, and on a collision with an obstacle (in either mode); truncation
after ``max_steps``. Stepping before the first
:meth:`~LaneKeepingEnv.reset` or after the episode ended raises :class:`ResetNeeded`.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded as _GymResetNeeded

from attclf.errors import UserError
from attclf.road import Road
from attclf.sim.config import EnvConfig
from attclf.sim.core import LaneKeepingCore
from attclf.sim.inputs import ActionError, check_actions

OBS_MODES = ("dict", "image", "state")
T = TypeVar("T")


class ResetNeeded(UserError, _GymResetNeeded):
    """``step`` called before ``reset`` or after the episode ended."""


class EnvConfigError(UserError, ValueError):
    """An environment config override that names no field or that the config refuses."""


def override(base: T, changes: Mapping, where: str) -> T:
    """The dataclass ``base`` with ``changes`` applied: keys are field names, nested dicts (or
    dotted keys, ``"camera.height"``) reach nested dataclasses, lists become tuples; the
    result is validated by the dataclasses' own checks. Raises :class:`EnvConfigError` (one
    line, naming the key) for an unknown key or a refused value."""
    fields = {f.name for f in dataclasses.fields(base) if f.init}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = str(key).partition(".")
        if head not in fields:
            raise EnvConfigError(f"unknown config key {where}.{head}; {type(base).__name__} fields are "
                                 f"{sorted(fields)}")
        current = kwargs.get(head, getattr(base, head))
        if rest:
            value = {rest: value}
        if current is None and isinstance(value, Mapping):
            current = _optional_default(base, head)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = override(current, value, f"{where}.{head}")
        elif isinstance(value, list) and isinstance(current, tuple):
            value = tuple(value)
        elif not _same_kind(current, value):
            raise EnvConfigError(f"config key {where}.{head} must be {_KINDS[type(current)]}, got {value!r}")
        kwargs[head] = value
    try:
        return dataclasses.replace(base, **kwargs)  # type: ignore[type-var]
    except (TypeError, ValueError, AttributeError) as exc:
        raise EnvConfigError(f"config {where}: {' '.join(str(exc).split())}") from None


_KINDS = {bool: "a bool", int: "an int", float: "a number", str: "a string"}


def _optional_default(base: Any, name: str) -> Any:
    """The default instance of the dataclass an optional field ``name`` of ``base`` holds
    (``obstacles: ObstacleConfig | None``), so a dict of overrides can switch it on."""
    hint = typing.get_type_hints(type(base))[name]
    for kind in typing.get_args(hint):
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            return kind()
    return None


def _same_kind(current: Any, value: Any) -> bool:
    """Whether ``value`` may replace the scalar field value ``current`` (other types: the
    dataclass checks decide)."""
    kind = type(current)
    if kind not in _KINDS:
        return True
    if kind is bool or isinstance(value, bool):
        return kind is bool and isinstance(value, (bool, np.bool_))
    if kind is float:
        return isinstance(value, (int, float, np.integer, np.floating))
    return isinstance(value, (int, np.integer) if kind is int else str)


def make_config(config: EnvConfig | Mapping | None, overrides: Mapping) -> EnvConfig:
    """The environment config: ``config`` (an :class:`EnvConfig`, a dict of overrides of the
    default one as in HighwayEnv's ``config={...}``, or ``None``), then keyword overrides."""
    if config is None:
        config = EnvConfig()
    elif isinstance(config, Mapping):
        config = override(EnvConfig(), config, "EnvConfig")
    elif not isinstance(config, EnvConfig):
        raise EnvConfigError(f"config must be an EnvConfig or a dict of overrides, got {type(config).__name__}")
    return override(config, overrides, "EnvConfig") if overrides else config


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
    """``(u_a, u_omega)``: the physical box, or ``[-1, 1]^2`` with ``config.normalize_actions``."""
    high = config.action_box_high.astype(np.float32)
    return spaces.Box(-high, high, dtype=np.float32)


class LaneKeepingEnv(gym.Env):
    """Single-car lane keeping with a camera (see the module docstring).

    Args:
        config: an :class:`EnvConfig`, or a dict of overrides of the default one, nested for
            nested configs (``config={"camera": {"height": 32}, "normalize_actions": True}``,
            or dotted keys ``"camera.height"``); keyword overrides are accepted too
            (``gym.make("attclf/LaneKeeping-v0", intervention=True)``). An unknown key or a
            refused value raises :class:`EnvConfigError`, one line naming it.
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns the last frame).
        obs_mode: ``"dict"``, ``"image"`` or ``"state"``.
        road_in_info: put the :class:`~attclf.road.Road` into ``info["road"]``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig | Mapping | None = None, render_mode: str | None = None, obs_mode: str = "dict",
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
            raise ActionError(f"action must have shape (2,) (u_a [m/s^2], u_omega [rad/s]), got shape {np.shape(action)}")
        u = check_actions(np.asarray(action, dtype=np.float64)[None], 1, self.config.action_box_high)
        reward, ended, _ = self.core.step(self.core.physical(u))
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
