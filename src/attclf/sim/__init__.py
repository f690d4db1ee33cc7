"""Camera simulator and lane-keeping environments (``attclf/LaneKeeping-v0``, registered by
``import attclf``); see docs/simulator.md."""

from __future__ import annotations

from attclf import ENV_ID
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.core import EnvConfig, ResetOptionError
from attclf.sim.env import LaneKeepingEnv, ResetNeeded
from attclf.sim.observation import to_observation, to_observations
from attclf.sim.render import Renderer
from attclf.sim.scene import Scene, SceneConfig, draw_scene
from attclf.sim.vec_env import LaneKeepingVecEnv

__all__ = ["ENV_ID", "Camera", "CameraConfig", "EnvConfig", "LaneKeepingEnv", "LaneKeepingVecEnv", "Renderer",
           "ResetNeeded", "ResetOptionError", "Scene", "SceneConfig", "draw_scene", "to_observation",
           "to_observations"]
