"""Camera simulator and lane-keeping environments (``attclf/LaneKeeping-v0``, registered by
``import attclf``); see docs/simulator.md."""

from __future__ import annotations

from attclf import ENV_ID
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.config import EnvConfig
from attclf.sim.env import EnvConfigError, LaneKeepingEnv, ResetNeeded
from attclf.sim.inputs import ActionError, ResetOptionError
from attclf.sim.observation import to_observation, to_observations
from attclf.sim.render import Renderer
from attclf.sim.scene import Scene, SceneConfig, draw_scene
from attclf.sim.vec_env import LaneKeepingVecEnv

__all__ = ["ENV_ID", "ActionError", "Camera", "CameraConfig", "EnvConfig", "EnvConfigError", "LaneKeepingEnv", "LaneKeepingVecEnv", "Renderer",
           "ResetNeeded", "ResetOptionError", "Scene", "SceneConfig", "draw_scene", "to_observation",
           "to_observations"]
