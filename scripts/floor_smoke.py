"""Import every public module and run each main path once: the smoke test of the dependency
floors (docs/export.md, "Dependency floors").

    PYTHONPATH=src /tmp/floors/bin/python scripts/floor_smoke.py
"""

import importlib

import gymnasium as gym
import numpy as np

MODULES = ["attclf.dynamics", "attclf.road", "attclf.clf", "attclf.qp", "attclf.sim", "attclf.control",
           "attclf.policies", "attclf.data", "attclf.evaluation", "attclf.uncertainty", "attclf.cli"]


def main() -> None:
    for name in MODULES:
        importlib.import_module(name)
    from attclf.control.clf_qp import CLFQPController
    from attclf.policies import LearnedPolicy, PolicyConfig, build_policy
    from attclf.sim import EnvConfig, LaneKeepingEnv
    from attclf.sim.observation import to_observation

    env = LaneKeepingEnv(EnvConfig())
    obs, info = env.reset(seed=1)
    for _ in range(3):
        obs, _, _, _, info = env.step(np.zeros(2, np.float32))
    u_clf = CLFQPController().act(to_observation(obs, info))
    u_net = LearnedPolicy(build_policy(PolicyConfig(kind="att_clf_image"))).act(to_observation(obs, info))
    print(f"ok: gymnasium {gym.__version__}, numpy {np.__version__}, CLF-QP u = {u_clf}, att-CLF u = {u_net}")


if __name__ == "__main__":
    main()
