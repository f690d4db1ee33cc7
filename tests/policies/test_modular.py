"""attclf.policies.modular: the perception stage's estimates into att-CLF (state) -- what it
reads (the gate), that it is the state policy on the estimated state, its LSTM memory, and the
perception.pt it loads."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from attclf.control.base import Observation
from attclf.evaluation.episode import episode_options, make_env
from attclf.evaluation.suite import SuiteConfig
from attclf.policies import BackboneConfig, HeadConfig, PolicyConfig, build_policy
from attclf.policies.checkpoint import CheckpointError, save_checkpoint
from attclf.policies.controller import LearnedPolicy
from attclf.policies.heads import HeadOutputs
from attclf.policies.modular import (
    PerceptionStatePolicy,
    estimated_observation,
    load_perception_net,
)
from attclf.road import Road
from attclf.sim.observation import access_of, gate, to_observation
from attclf.state import MU, D, S

SMALL = BackboneConfig(channels=(8, 8, 8, 8, 8), groups=4, lstm_hidden=16)
# The perception stage's network: att-CLF (image)'s, its estimate heads blind to the sensors.
PERCEPTION = PolicyConfig(kind="att_clf_image", backbone=SMALL, heads=HeadConfig(sensors_to_estimates=False))


def nets(seed: int = 0):
    """An untrained ``(perception, state policy)`` pair."""
    torch.manual_seed(seed)
    return build_policy(PERCEPTION), build_policy(PolicyConfig(kind="att_clf_state"))


@pytest.fixture(scope="module")
def frames():
    """The first 6 steps of the suite's first episode, as the full (ungated) observations."""
    suite = SuiteConfig(episodes=1, steps=6)
    env = make_env(suite, render=True)
    obs, info = env.reset(seed=suite.seed, options=episode_options(suite.seed))
    out = []
    for _ in range(6):
        out.append(to_observation(obs, info))
        obs, _, _, _, info = env.step(np.array([0.0, 0.05]))
    return out


def privileged_changed(o):
    """``o`` with the true s, d, mu, kappa and the road changed (the frame and sensors kept)."""
    x = np.array(o.state, dtype=np.float64)
    x[S] += 3.0
    x[D] += 0.4
    x[MU] -= 0.05
    return dataclasses.replace(o, state=x, kappa=o.kappa + 0.02, road=Road.random(7))


def drive(ctrl, observations):
    """The controls ``(T, 2)`` of ``ctrl`` on ``observations`` through the gate, from a reset."""
    ctrl.reset()
    return np.stack([ctrl.act(gate(o, access_of(ctrl))) for o in observations])


def test_it_reads_only_the_camera_and_the_sensors(frames):
    ctrl = PerceptionStatePolicy(*nets())
    assert access_of(ctrl) == "image" and ctrl.observation == "image"
    changed = [privileged_changed(o) for o in frames]
    u = drive(ctrl, frames)
    np.testing.assert_array_equal(drive(ctrl, changed), u)
    assert np.isfinite(u).all()
    # The same state policy on the true state does see the change: the check above could fail.
    state = LearnedPolicy(ctrl.policy.net)
    assert np.abs(drive(state, changed) - drive(state, frames)).max() > 1e-4


def test_it_is_the_state_policy_on_the_estimated_state_with_lstm_memory(frames):
    perception, policy = nets()
    ctrl = PerceptionStatePolicy(perception, policy)
    state = LearnedPolicy(policy)
    fresh = PerceptionStatePolicy(perception, policy)  # memory from zero at every frame
    ctrl.reset()
    gap = 0.0
    for k, o in enumerate(frames):
        u = ctrl.act(gate(o, "image"))
        h = ctrl.last_heads
        assert h is not None and h.d_logvar is not None and h.k1 is not None  # estimates and attention
        d, mu, kappa = (float(t.reshape(-1)[0]) for t in (h.d_mean, h.mu_mean, h.kappa_mean))
        # att-CLF (state) on the true state set to the estimates: the same control, bit for bit
        seen = dataclasses.replace(o, state=np.array([0.0, d, mu, *o.state[3:]]), kappa=kappa)
        state.reset()
        np.testing.assert_array_equal(u, state.act(seen))
        fresh.reset()
        fresh.act(gate(o, "image"))
        gap = max(gap, abs(float(fresh.last_heads.d_mean.reshape(-1)[0]) - d)) if k else gap
        assert ctrl.memory is not None
    assert gap > 0  # after the first frame the estimates carry the LSTM's memory
    ctrl.reset()
    assert ctrl.memory is None
    np.testing.assert_array_equal(drive(ctrl, frames), drive(PerceptionStatePolicy(perception, policy), frames))


def test_with_perfect_perception_it_drives_as_the_state_policy_on_the_truth(frames):
    perception, policy = nets()
    o = frames[0]
    truth = {"d": 0.37, "mu": -0.06, "kappa": 0.012}
    sc = perception.config.heads.scaling
    mlp = perception.mlp
    for name, value in truth.items():  # the head's mean is the true value, whatever the image
        mlp.zero_output(name)
        offset, scale = getattr(sc, name)
        with torch.no_grad():
            mlp.biases[-1][mlp.names.index(name), 0, 0] = (value - offset) / scale
    x = np.array(o.state, dtype=np.float64)
    x[D], x[MU] = truth["d"], truth["mu"]
    true = dataclasses.replace(o, state=x, kappa=truth["kappa"])
    ctrl, state = PerceptionStatePolicy(perception, policy), LearnedPolicy(policy)
    u = drive(ctrl, [true])[0]
    np.testing.assert_allclose(u, drive(state, [true])[0], rtol=0, atol=1e-5)
    # ... and not as on another state (the comparison could fail)
    off = dataclasses.replace(true, state=x + np.array([0, 0.3, 0, 0, 0]))
    assert np.abs(drive(state, [off])[0] - u).max() > 1e-4


def test_estimated_observation_of_one_and_of_a_batch():
    z = torch.zeros(2, 1)
    h = HeadOutputs(v=z, delta=z, d_mean=torch.tensor([[0.1], [0.2]]), mu_mean=torch.tensor([[0.01], [0.02]]),
                    kappa_mean=torch.tensor([[0.003], [0.004]]))
    obs = Observation(state=np.full((2, 5), np.nan), kappa=np.full(2, np.nan), t=np.zeros(2))  # type: ignore[arg-type]
    obs.state[:, 3:] = [[8.0, 0.01], [7.5, -0.02]]
    out = estimated_observation(obs, h)
    np.testing.assert_allclose(out.state, [[0, 0.1, 0.01, 8.0, 0.01], [0, 0.2, 0.02, 7.5, -0.02]], rtol=1e-6)
    np.testing.assert_allclose(out.kappa, [0.003, 0.004], rtol=1e-6)
    assert out.image is None and out.road is None and np.isnan(obs.state[:, :3]).all()  # obs itself is kept
    one = estimated_observation(Observation(state=obs.state[0], kappa=float("nan")),
                                dataclasses.replace(h, d_mean=h.d_mean[:1], mu_mean=h.mu_mean[:1],
                                                    kappa_mean=h.kappa_mean[:1]))
    assert one.state.shape == (5,) and isinstance(one.kappa, float)
    with pytest.raises(ValueError, match="2 observations but 1 perception estimates"):
        estimated_observation(obs, dataclasses.replace(h, d_mean=h.d_mean[:1], mu_mean=h.mu_mean[:1],
                                                       kappa_mean=h.kappa_mean[:1]))


def test_it_refuses_a_policy_that_is_not_the_state_policy():
    perception, policy = nets()
    with pytest.raises(ValueError, match="kind 'att_clf_state'"):
        PerceptionStatePolicy(perception, perception)
    with pytest.raises(ValueError, match="has no Gaussian state heads"):
        PerceptionStatePolicy(build_policy(PolicyConfig(kind="v_e2e", backbone=SMALL)), policy)


def test_load_perception_net_reads_what_the_stage_writes(tmp_path):
    from attclf.training.perception import PerceptionConfig, estimator, save_perception
    from attclf.training.perception_init import load_perception

    cfg = PerceptionConfig(policy=PERCEPTION, frames="f", data="d", seed=3)
    net = estimator(cfg)
    save_perception(tmp_path / "perception.pt", net, cfg, {"steps": 1})
    loaded = load_perception_net(tmp_path / "perception.pt")
    assert loaded.kind == "att_clf_image" and not loaded.training
    a, b = net.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the training side's loader reads the same file into a policy
    assert load_perception(build_policy(PERCEPTION), tmp_path / "perception.pt") == ["d", "mu", "kappa"]

    with pytest.raises(CheckpointError, match="no perception checkpoint"):
        load_perception_net(tmp_path / "missing.pt")
    save_checkpoint(tmp_path / "best.pt", build_policy(PolicyConfig(kind="att_clf_state")))
    with pytest.raises(CheckpointError, match="is not a perception checkpoint"):
        load_perception_net(tmp_path / "best.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="is not a readable perception checkpoint"):
        load_perception_net(tmp_path / "junk.pt")
    other = PerceptionConfig(policy=dataclasses.replace(PERCEPTION, backbone=dataclasses.replace(SMALL, lstm_hidden=8)),
                             frames="f", data="d")
    torch.save({"model": net.state_dict(), "config": dataclasses.asdict(other), "record": {}}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="does not fit"):
        load_perception_net(tmp_path / "bad.pt")
