"""attclf.sim.observation: the one gate between the ground truth and a controller."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.control.base import Observation
from attclf.evaluation.episode import make_env
from attclf.evaluation.suite import SuiteConfig
from attclf.evaluation.wrappers import OracleController, UncertaintyController
from attclf.policies import BackboneConfig, PolicyConfig, build_policy
from attclf.policies.controller import LearnedPolicy
from attclf.road import Road
from attclf.sim.observation import READS, access_of, gate, to_observation
from attclf.state import MU, D, S

SMALL = BackboneConfig(channels=(8, 8, 8, 8, 8), groups=4, lstm_hidden=16)


@pytest.fixture(scope="module")
def step():
    """One step of the suite's first episode: ``(obs, info)`` with the road in the info."""
    suite = SuiteConfig(episodes=1, steps=3)
    env = make_env(suite, render=True)
    return env.reset(seed=suite.seed, options={"road_seed": suite.seed, "scene_seed": suite.seed})


def policy(kind: str) -> LearnedPolicy:
    torch.manual_seed(0)
    return LearnedPolicy(build_policy(PolicyConfig(kind=kind, backbone=SMALL)))


def privileged_changed(info: dict) -> dict:
    """``info`` with every privileged field changed: the true d, mu, kappa, s, the road and the scene."""
    out = dict(info)
    x = np.array(info["x"], dtype=np.float64)
    x[S] += 3.0
    x[D] += 0.4
    x[MU] -= 0.05
    out["x"], out["kappa"] = x, info["kappa"] + 0.02
    out["road"] = Road.random(7)
    out["scene"] = {**info["scene"], "time": "night", "glare": 1.0}
    out["world_pose"] = info["world_pose"] + 5.0
    return out


def action(controller, obs: dict, info: dict) -> np.ndarray:
    """The control ``controller`` computes from ``(obs, info)`` handed over as the runners do."""
    controller.reset()
    return controller.act(gate(to_observation(obs, info), access_of(controller)))


@pytest.mark.parametrize("kind", ["v_e2e", "e2e_clf", "e2e_clf_uref", "att_clf_image"])
def test_an_image_policy_does_not_see_the_privileged_fields(step, kind):
    obs, info = step
    ctrl = policy(kind)
    assert access_of(ctrl) == "image"
    np.testing.assert_array_equal(action(ctrl, obs, privileged_changed(info)), action(ctrl, obs, info))
    up = UncertaintyController(policy(kind), 4) if kind != "v_e2e" else None
    if up is not None:
        up.reseed(1)
        a = action(up, obs, info)
        up.reseed(1)
        np.testing.assert_array_equal(action(up, obs, privileged_changed(info)), a)


def test_the_oracle_sees_the_true_d_mu_kappa(step):
    obs, info = step
    oracle = OracleController(policy("att_clf_image"))
    assert access_of(oracle) == "oracle"
    assert not np.allclose(action(oracle, obs, privileged_changed(info)), action(oracle, obs, info))
    seen = gate(to_observation(obs, privileged_changed(info)), "oracle")
    assert seen.state[D] == info["x"][D] + 0.4 and seen.road is None and np.isnan(seen.state[S])


def test_the_state_policy_reads_the_true_state_and_nothing_else(step):
    obs, info = step
    ctrl = policy("att_clf_state")
    assert access_of(ctrl) == "state"
    seen = gate(to_observation(obs, info), "state")
    assert seen.image is None and seen.road is None
    np.testing.assert_array_equal(seen.state, info["x"])
    assert not np.allclose(action(ctrl, obs, privileged_changed(info)), action(ctrl, obs, info))


def test_gate_hides_what_an_access_may_not_read():
    rng = np.random.default_rng(0)
    one = Observation(state=np.arange(5.0), kappa=0.01, image=rng.integers(0, 255, (4, 6, 3), dtype=np.uint8),
                      road=Road.random(1), t=0.3)
    for access, fields in READS.items():
        seen = gate(one, access)
        for i, name in enumerate(("s", "d", "mu", "v", "delta")):
            assert np.isnan(seen.state[i]) != (name in fields), (access, name)
        assert np.isnan(seen.kappa) != ("kappa" in fields)
        assert (seen.image is None) != ("image" in fields) and (seen.road is None) != ("road" in fields)
        assert seen.t == 0.3
    assert gate(one, "full") is one and one.state[D] == 1.0  # the caller's observation is never changed
    batch = Observation(state=np.ones((3, 5)), kappa=np.full(3, 0.02), image=None, road=[None] * 3, t=np.zeros(3))
    seen = gate(batch, "image")
    assert np.isnan(seen.state[:, :3]).all() and (seen.state[:, 3:] == 1).all() and np.isnan(seen.kappa).all()
    with pytest.raises(ValueError, match="access must be one of"):
        gate(one, "all")

    class Sneaky:
        reads = "everything"

    with pytest.raises(ValueError, match="reads must be one of"):
        access_of(Sneaky())
    assert access_of(object()) == "full"
