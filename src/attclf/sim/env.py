"""``attclf/LaneKeeping-v0``: one car, a front camera, a random road and scene per episode.

Observation ``Dict``:

* ``image``: ``(H, W, 3)`` uint8 front-camera frame;
* ``state``: ``(d, mu, v, delta, kappa)`` float32 [m, rad, m/s, rad, 1/m] (``v, delta``
  carry the optional sensor noise).

Action ``Box``: ``(u_a, u_omega)`` within ``[-u_a_max, u_a_max] x [-u_omega_max, u_omega_max]``
[m/s^2, rad/s]; out-of-box (beyond 1e-6), NaN and wrongly shaped actions raise ``ValueError``.

``info`` is the ground truth: ``s``, ``x`` (full state), ``kappa``, ``world_pose``
``(X, Y, psi)``, ``t``, ``step``, ``interventions``, ``u_applied``, ``at_steering_stop``,
``scene`` (factors and parameters) and ``road`` (the :class:`attclf.road.Road`).

Reward ``1 - (d / (w/2))^2``. Termination when ``|d| > w/2`` (the car left the lane), unless
``intervention`` mode is on; truncation after ``max_steps``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from attclf.sim.core import EnvConfig, LaneKeepingCore, check_actions


def observation_space(config: EnvConfig) -> spaces.Dict:
    """The observation space of one car."""
    H, W = config.camera.height, config.camera.width
    vp = config.vehicle
    lo = np.array([-10.0, -math.pi, vp.v_min - 10.0, -math.pi / 2, -10.0], dtype=np.float32)
    hi = np.array([10.0, math.pi, vp.v_max + 10.0, math.pi / 2, 10.0], dtype=np.float32)
    return spaces.Dict({"image": spaces.Box(0, 255, (H, W, 3), dtype=np.uint8),
                        "state": spaces.Box(lo, hi, dtype=np.float32)})


def action_space(config: EnvConfig) -> spaces.Box:
    high = config.action_high.astype(np.float32)
    return spaces.Box(-high, high, dtype=np.float32)


class LaneKeepingEnv(gym.Env):
    """Single-car lane keeping with a camera (see the module docstring).

    Args:
        config: the environment config; keyword overrides of its top-level fields are
            accepted too (``gym.make("attclf/LaneKeeping-v0", intervention=True)``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides) -> None:
        import dataclasses
        config = config or EnvConfig()
        if overrides:
            config = dataclasses.replace(config, **overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self.observation_space = observation_space(config)
        self.action_space = action_space(config)
        self.core = LaneKeepingCore(1, config)
        self._last_image: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset_car(0, np.random.default_rng(self.np_random.integers(2**63)), options)
        return self._observe()

    def step(self, action):
        if np.shape(action) != (2,):
            raise ValueError(f"action must have shape (2,) (u_a [m/s^2], u_omega [rad/s]), got shape {np.shape(action)}")
        u = check_actions(np.asarray(action, dtype=np.float64)[None], 1, self.config.action_high)
        reward, terminated, _ = self.core.step(u)
        obs, info = self._observe()
        truncated = bool(self.core.steps[0] >= self.config.max_steps) and not bool(terminated[0])
        return obs, float(reward[0]), bool(terminated[0]), truncated, info

    def render(self):
        return self._last_image

    def _observe(self):
        kappa = self.core.kappa()
        image = self.core.images()[0]
        self._last_image = image
        obs = {"image": image, "state": self.core.states(kappa)[0]}
        return obs, self.core.info(0, float(kappa[0]))
