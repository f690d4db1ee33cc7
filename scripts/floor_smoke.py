"""Import every public module and run one step of each main path (floor-version check)."""
import importlib, numpy as np, torch
mods = ["attclf.dynamics", "attclf.road", "attclf.clf", "attclf.qp", "attclf.sim", "attclf.control",
        "attclf.policies", "attclf.data", "attclf.evaluation", "attclf.uncertainty", "attclf.cli"]
for m in mods:
    importlib.import_module(m)
from attclf.sim import LaneKeepingEnv, EnvConfig
import gymnasium as gym
env = LaneKeepingEnv(EnvConfig())
obs, info = env.reset(seed=1)
for _ in range(3):
    obs, r, term, trunc, info = env.step(np.zeros(2, np.float32))
from attclf.control.clf_qp import CLFQPController
from attclf.sim.observation import to_observation
u = CLFQPController().act(to_observation(obs, info))
from attclf.policies import build_policy, PolicyConfig, LearnedPolicy
pol = LearnedPolicy(build_policy(PolicyConfig(kind="att_clf_image")))
print("ok", gym.__version__, np.__version__, u, pol.act(to_observation(obs, info)))
