"""``LaneKeepingVecEnv``: many cars stepped together and rendered in one call.

A :class:`gymnasium.vector.VectorEnv` with ``NEXT_STEP`` autoreset (gymnasium's default):
when a car's episode ends, the next :meth:`step` starts a new episode for it, ignores its
action and returns its first observation with reward 0. ``reset(options={"reset_mask": m})``
restarts only the cars where ``m`` is true.

Observations are batched as in :class:`~attclf.sim.env.LaneKeepingEnv`'s ``obs_mode``: ``image
(n, H, W, 3)`` uint8 and/or ``state (n, 5)`` float32. ``infos`` holds arrays over cars (``s``,
``x (n, 5)``, ``kappa``, ``world_pose (n, 3)``, ``t``, ``step``, ``interventions``,
``u_applied``, ``at_steering_stop``, ``road_seed``), ``reward_terms`` (a dict of ``(n,)`` arrays,
each reward term by name) plus the list ``scene`` (and the list
``road`` with ``road_in_info=True``). With obstacles, the lists ``obstacles`` and
``obstacle_truths`` (``(K_i, 4)`` per car) and the arrays ``collision``, ``collisions`` and
``clearance``.

Registered as the vector entry point of ``attclf/LaneKeeping-v0``:
``gymnasium.make_vec("attclf/LaneKeeping-v0", 64, vectorization_mode="vector_entry_point")``.

Usage::

    env = LaneKeepingVecEnv(64, EnvConfig(intervention=True))
    obs, infos = env.reset(seed=0)
    obs, reward, terminated, truncated, infos = env.step(np.zeros((64, 2)))
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from attclf.sim.config import EnvConfig
from attclf.sim.core import REWARD_TERMS, LaneKeepingCore
from attclf.sim.env import (
    ResetNeeded,
    action_space,
    check_obs_mode,
    make_config,
    observation_space,
    select,
)
from attclf.sim.inputs import ResetOptionError, check_actions, check_options

_ARRAY_KEYS = ("s", "x", "kappa", "world_pose", "t", "step", "interventions", "u_applied", "at_steering_stop",
               "road_seed")


class LaneKeepingVecEnv(VectorEnv):
    """``num_envs`` independent lane-keeping cars (see the module docstring).

    Args:
        num_envs: number of cars.
        config, obs_mode, road_in_info, overrides: as for :class:`~attclf.sim.env.LaneKeepingEnv`.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int, config: EnvConfig | Mapping | None = None, obs_mode: str = "dict",
                 road_in_info: bool = False, **overrides) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.config = config = make_config(config, overrides)
        self.num_envs = num_envs = int(num_envs)
        self.obs_mode = check_obs_mode(obs_mode)
        self.road_in_info = bool(road_in_info)
        self.single_observation_space = observation_space(config, obs_mode)
        self.single_action_space = action_space(config)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.core = LaneKeepingCore(num_envs, config)
        self._seed_rng = np.random.default_rng()
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        self._started = np.zeros(num_envs, dtype=bool)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset all cars (or those in ``options["reset_mask"]``).

        ``seed``: one int (car ``i`` gets a stream derived from ``(seed, i)``) or one per car.
        ``options``: ``reset_mask`` and per-car options under ``per_env`` (a list of dicts
        as for :meth:`LaneKeepingEnv.reset`).
        """
        opts = check_options(options, ("reset_mask", "per_env"))
        mask = np.asarray(opts.pop("reset_mask", np.ones(self.num_envs, dtype=bool)), dtype=bool)
        per_env = opts.pop("per_env", None) or [None] * self.num_envs
        if mask.shape != (self.num_envs,) or len(per_env) != self.num_envs:
            raise ResetOptionError(f"reset_mask and per_env must have {self.num_envs} entries")
        if isinstance(seed, (list, tuple, np.ndarray)):
            seeds = [int(x) for x in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"need {self.num_envs} seeds, got {len(seeds)}")
            rngs = [np.random.default_rng(x) for x in seeds]
        elif seed is not None:
            self._seed_rng = np.random.default_rng(seed)
            rngs = [np.random.default_rng([int(seed), i]) for i in range(self.num_envs)]
        else:
            rngs = [np.random.default_rng(self._seed_rng.integers(2**63)) for _ in range(self.num_envs)]
        for i in np.flatnonzero(mask):
            self.core.reset_car(int(i), rngs[i], per_env[i])
        self._needs_reset[mask] = False
        self._started[mask] = True
        return self._observe()

    def step(self, actions):
        if not self._started.all():
            raise ResetNeeded(f"LaneKeepingVecEnv.step before reset of cars {np.flatnonzero(~self._started).tolist()}: "
                              "call reset() first")
        u = self.core.physical(check_actions(actions, self.num_envs, self.config.action_box_high))
        restart = self._needs_reset.copy()
        for i in np.flatnonzero(restart):
            self.core.reset_car(int(i), np.random.default_rng(self._seed_rng.integers(2**63)))
        reward, terminated, _ = self.core.step(u, active=~restart)
        truncated = (self.core.steps >= self.config.max_steps) & ~terminated
        reward[restart] = 0.0
        terminated[restart] = False
        truncated[restart] = False
        self._needs_reset = terminated | truncated
        obs, infos = self._observe()
        return obs, reward, terminated, truncated, infos

    def _observe(self):
        kappa = self.core.kappa()
        image = self.core.images() if self.obs_mode != "state" else None
        obs = select(self.obs_mode, image, self.core.states(kappa))
        per = [self.core.info(i, float(kappa[i]), road=self.road_in_info) for i in range(self.num_envs)]
        infos = {k: np.stack([p[k] for p in per]) for k in _ARRAY_KEYS}
        infos["scene"] = [p["scene"] for p in per]
        infos["reward_terms"] = {name: np.array([p["reward_terms"][name] for p in per]) for name in REWARD_TERMS}
        if self.config.obstacles is not None:
            infos.update({k: [p[k] for p in per] for k in ("obstacles", "obstacle_truths")})
            infos.update({k: np.array([p[k] for p in per]) for k in ("collision", "collisions", "clearance")})
        if self.road_in_info:
            infos["road"] = [p["road"] for p in per]
        return obs, infos
