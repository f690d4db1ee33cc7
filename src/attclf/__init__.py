"""attclf: stability attention in control Lyapunov functions for end-to-end driving.

Wang, Xiao et al., "Learning Stability Attention in Vision-based End-to-end Driving
Policies", L4DC 2023. Modules follow the paper's data flow; see docs/ARCHITECTURE.md.

``import attclf`` is light: it registers the gymnasium environment ``attclf/LaneKeeping-v0``
(by entry-point strings, so neither torch nor :mod:`attclf.sim` is imported until
``gymnasium.make`` or ``gymnasium.make_vec`` builds one) and resolves the names of
:data:`__all__` on first access from the modules that define them.
"""

from __future__ import annotations

import importlib

import gymnasium as _gym

__version__ = "0.1.0"

ENV_ID = "attclf/LaneKeeping-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="attclf.sim.env:LaneKeepingEnv",
                  vector_entry_point="attclf.sim.vec_env:LaneKeepingVecEnv", max_episode_steps=None,
                  disable_env_checker=False)

# Public name -> the module that defines it (imported on first access).
_LAZY = {
    "solve_qp": "attclf.qp",
    "AttCLFQP": "attclf.clf",
    "EnvConfig": "attclf.sim",
    "LaneKeepingEnv": "attclf.sim",
    "LaneKeepingVecEnv": "attclf.sim",
    "PolicyConfig": "attclf.policies",
    "build_policy": "attclf.policies",
    "LearnedPolicy": "attclf.policies",
    "VE2E": "attclf.policies",
    "E2ECLF": "attclf.policies",
    "AttCLFState": "attclf.policies",
    "AttCLFImage": "attclf.policies",
    "TrainConfig": "attclf.training",
    "train": "attclf.training",
    "evaluate": "attclf.evaluation",
}

__all__ = ["ENV_ID", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'attclf' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
