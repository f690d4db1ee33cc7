"""Camera simulator and lane-keeping environments.

Importing this package registers ``attclf/LaneKeeping-v0`` with gymnasium.
"""

from __future__ import annotations

import gymnasium as gym

from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.core import EnvConfig
from attclf.sim.env import LaneKeepingEnv
from attclf.sim.observation import to_observation, to_observations
from attclf.sim.render import Renderer
from attclf.sim.scene import Scene, SceneConfig, draw_scene
from attclf.sim.vec_env import LaneKeepingVecEnv

ENV_ID = "attclf/LaneKeeping-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="attclf.sim.env:LaneKeepingEnv", max_episode_steps=None,
                 disable_env_checker=False)

__all__ = ["ENV_ID", "Camera", "CameraConfig", "EnvConfig", "LaneKeepingEnv", "LaneKeepingVecEnv", "Renderer",
           "Scene", "SceneConfig", "draw_scene", "to_observation", "to_observations"]
