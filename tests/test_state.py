"""Tests for attclf.state: the layouts agree with the modules that produce the vectors."""

import numpy as np
import pytest
import torch

from attclf import state
from attclf.state import (
    ATTENTION,
    CONTROL,
    DATASET,
    ESTIMATE,
    OBSERVED,
    PLANT,
    SENSORS,
    InitialStateConfig,
    Layout,
)


def test_named_indices_follow_the_layouts():
    assert tuple(PLANT.index(n) for n in PLANT.names) == (state.S, state.D, state.MU, state.V, state.DELTA)
    assert (state.U_A, state.U_OMEGA) == (0, 1) and CONTROL.names == ("u_a", "u_omega")
    assert state.STATE_DIM == 5 and state.CONTROL_DIM == 2 and DATASET.names[state.KAPPA] == "kappa"
    assert DATASET.take(ESTIMATE) == [1, 2, 5] and DATASET.take(SENSORS) == [3, 4]
    assert DATASET.take(OBSERVED) == [1, 2, 3, 4, 5] and DATASET.take(PLANT) == [0, 1, 2, 3, 4]
    assert OBSERVED.take(SENSORS) == [2, 3] and len(ATTENTION) == 3
    with pytest.raises(KeyError, match="kappa"):
        PLANT.index("kappa")
    with pytest.raises(ValueError, match="distinct"):
        Layout(("d", "d"))


def test_env_observation_state_is_the_observed_layout():
    """The env's observation "state" is OBSERVED of the plant state and curvature in info."""
    from attclf.sim import EnvConfig, LaneKeepingEnv

    env = LaneKeepingEnv(EnvConfig(render=False, max_steps=3))
    obs, info = env.reset(seed=3)
    full = np.append(np.asarray(info["x"]), info["kappa"])  # the DATASET layout
    np.testing.assert_allclose(obs["state"], full[DATASET.take(OBSERVED)], rtol=1e-6, atol=1e-6)


def test_initial_state_config_samples_inside_its_ranges():
    cfg = InitialStateConfig(d0_max=1.0, mu0_max=0.2, v0=6.0, v0_jitter=1.0, s0_max=5.0)
    rng = np.random.default_rng(0)
    x = np.stack([cfg.sample(rng) for _ in range(500)])
    assert x.shape == (500, 5) and (x[:, state.DELTA] == 0).all()
    lo, hi = np.array([0, -1.0, -0.2, 5.0]), np.array([5.0, 1.0, 0.2, 7.0])
    assert ((x[:, :4] >= lo) & (x[:, :4] <= hi)).all()
    assert (x[:, :4].min(0) < lo + 0.1 * (hi - lo)).all() and (x[:, :4].max(0) > hi - 0.1 * (hi - lo)).all()
    with pytest.raises(ValueError, match="d0_max"):
        InitialStateConfig(d0_max=-1.0)
    with pytest.raises(ValueError, match="inside the lane"):
        InitialStateConfig(d0_max=2.5).check(lane_width=4.0, v_min=0.0, v_max=15.0, road_length=500.0)
    with pytest.raises(ValueError, match="initial speed"):
        InitialStateConfig(v0=14.8).check(lane_width=4.0, v_min=0.0, v_max=15.0, road_length=500.0)


def test_env_draws_its_initial_state_from_its_initial_state_config():
    """EnvConfig holds an InitialStateConfig (defaults included) and reset draws x0 from it."""
    from attclf.sim import EnvConfig, LaneKeepingEnv

    assert EnvConfig().initial == InitialStateConfig()
    point = InitialStateConfig(d0_max=0.0, mu0_max=0.0, v0=5.0, v0_jitter=0.0, s0_max=0.0)
    _, info = LaneKeepingEnv(EnvConfig(render=False, initial=point)).reset(seed=3)
    assert np.array_equal(info["x"], [0.0, 0.0, 0.0, 5.0, 0.0])
    wide = InitialStateConfig(d0_max=1.0, mu0_max=0.2, v0=6.0, v0_jitter=1.0, s0_max=5.0)
    env = LaneKeepingEnv(EnvConfig(render=False, initial=wide))
    x = np.stack([env.reset(seed=s)[1]["x"] for s in range(20)])
    assert np.all(np.abs(x[:, state.D]) <= 1.0) and np.all(x[:, state.S] <= 5.0)
    assert np.all(np.abs(x[:, state.V] - 6.0) <= 1.0) and np.abs(x[:, state.D]).max() > 0.5
    with pytest.raises(ValueError, match="EnvConfig.initial: d0_max"):
        EnvConfig(initial=InitialStateConfig(d0_max=2.5))


def test_dynamics_reads_the_same_indices():
    from attclf import dynamics

    x = torch.tensor([[1.0, 0.5, 0.1, 8.0, 0.05]], dtype=torch.float64)
    xdot = dynamics.derivative(x, torch.tensor([[0.3, -0.2]], dtype=torch.float64), 0.0)
    assert xdot[0, state.V] == 0.3 and xdot[0, state.DELTA] == -0.2
