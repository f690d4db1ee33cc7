"""The gymnasium environment, its vectorized form and the Observation helper."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import attclf.sim  # noqa: F401  registers the env
from attclf.control import Controller, Observation
from attclf.road import Road
from attclf.sim import ENV_ID, CameraConfig, EnvConfig, LaneKeepingEnv, LaneKeepingVecEnv, to_observation, to_observations

SMALL = CameraConfig(height=24, width=60)


def small(**kw):
    return EnvConfig(camera=SMALL, **kw)


def test_check_env_passes():
    env = gym.make(ENV_ID, config=small())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's advice to normalise the action box
        check_env(env.unwrapped, skip_render_check=True)


def test_spaces_and_info():
    env = LaneKeepingEnv(small())
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (24, 60, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (5,) and obs["state"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for key in ("s", "x", "kappa", "world_pose", "t", "interventions", "scene", "road"):
        assert key in info
    assert isinstance(info["road"], Road)
    x = info["x"]
    assert abs(x[1]) <= 1.5 and abs(x[2]) <= 0.3 and 7.0 <= x[3] <= 9.0
    np.testing.assert_allclose(obs["state"][:4], x[1:5], rtol=1e-6, atol=1e-6)
    assert {"time", "weather", "season", "center_line", "glare"} <= set(info["scene"])


def _rollout(seed, steps=4):
    env = LaneKeepingEnv(small())
    obs, info = env.reset(seed=seed)
    out = [(obs["image"].copy(), obs["state"].copy())]
    for k in range(steps):
        obs, *_ = env.step(np.array([0.5, 0.1 * (-1) ** k]))
        out.append((obs["image"].copy(), obs["state"].copy()))
    return out


def test_same_seed_same_images_and_states():
    a, b, c = _rollout(7), _rollout(7), _rollout(8)
    for (ia, sa), (ib, sb) in zip(a, b):
        assert np.array_equal(ia, ib) and np.array_equal(sa, sb)
    assert not np.array_equal(a[0][0], c[0][0])


@pytest.mark.parametrize("action, match", [
    (np.array([np.nan, 0.0]), "finite"),
    (np.zeros(3), "shape"),
    (np.zeros((1, 2)), "shape"),
    (np.array([7.5, 0.0]), "u_a = 7.5"),
    (np.array([0.0, -1.01]), "u_omega = -1.01"),
])
def test_invalid_actions_raise(action, match):
    env = LaneKeepingEnv(small(render=False))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_action_on_box_edge_within_tolerance_is_accepted():
    env = LaneKeepingEnv(small(render=False))
    env.reset(seed=0)
    env.step(np.array([7.0 + 5e-7, -1.0 - 5e-7]))


def test_options_termination_and_intervention():
    opts = {"road": Road.straight(), "state": [5.0, 1.9, 0.3, 8.0, 0.0]}
    env = LaneKeepingEnv(small(render=False))
    obs, info = env.reset(seed=0, options=opts)
    assert info["x"][1] == pytest.approx(1.9)
    _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert terminated and not truncated and abs(info["x"][1]) > 2.0
    env = LaneKeepingEnv(small(render=False, intervention=True))
    env.reset(seed=0, options=opts)
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert not terminated and info["interventions"] == 1 and info["x"][1] == 0.0


def test_truncation_at_max_steps():
    env = LaneKeepingEnv(small(render=False, max_steps=3))
    env.reset(seed=0, options={"road": Road.straight(), "d": 0.0, "mu": 0.0})
    flags = [env.step(np.zeros(2))[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_steering_stop_and_speed_range_are_plant_limits():
    env = LaneKeepingEnv(small(render=False))
    env.reset(seed=0, options={"road": Road.straight(), "state": [0.0, 0.0, 0.0, 0.2, 0.7]})
    _, _, _, _, info = env.step(np.array([-7.0, 1.0]))
    assert info["x"][4] == pytest.approx(0.75) and info["at_steering_stop"]
    assert info["x"][3] == pytest.approx(0.0)


def test_imperfections_off_by_default_and_switchable():
    env = LaneKeepingEnv(small(render=False, sensor_noise=(0.5, 0.05), actuator_lag=0.3))
    obs, info = env.reset(seed=1)
    assert not np.isclose(obs["state"][2], info["x"][3])
    _, _, _, _, info = env.step(np.array([1.0, 0.0]))
    assert 0 < info["u_applied"][0] < 1.0  # lagged
    with pytest.raises(ValueError, match="process_noise"):
        EnvConfig(process_noise=(0.1, -1.0, 0.0, 0.0))


class _Straight:
    def reset(self):
        pass

    def act(self, obs: Observation) -> np.ndarray:
        assert obs.state.shape == (5,) and obs.image is not None and obs.road is not None
        return np.array([0.0, float(np.clip(-obs.state[1] - 2 * obs.state[2], -1, 1))])


def test_any_controller_can_drive_through_the_helper():
    ctrl = _Straight()
    assert isinstance(ctrl, Controller)
    env = LaneKeepingEnv(small())
    obs, info = env.reset(seed=3)
    for _ in range(3):
        o = to_observation(obs, info)
        assert o.state[0] == info["s"] and o.t == info["t"]
        obs, _, term, trunc, info = env.step(ctrl.act(o))


def test_vector_env_batches_and_autoresets():
    venv = LaneKeepingVecEnv(3, small(max_steps=2))
    obs, infos = venv.reset(seed=5)
    assert obs["image"].shape == (3, 24, 60, 3) and obs["state"].shape == (3, 5)
    assert venv.observation_space.contains(obs)
    obs, rew, term, trunc, infos = venv.step(np.zeros((3, 2)))
    obs, rew, term, trunc, infos = venv.step(np.zeros((3, 2)))
    assert trunc.all()
    obs, rew, term, trunc, infos = venv.step(np.zeros((3, 2)))  # next-step autoreset
    assert (infos["step"] == 0).all() and (rew == 0).all()
    assert len(to_observations(obs, infos)) == 3
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 2)))


def test_vector_env_is_deterministic_and_matches_per_car_seeds():
    a = LaneKeepingVecEnv(2, small())
    b = LaneKeepingVecEnv(2, small())
    oa, _ = a.reset(seed=[11, 12])
    ob, _ = b.reset(seed=[11, 12])
    assert np.array_equal(oa["image"], ob["image"])
    u = np.array([[0.3, 0.2], [-0.3, -0.2]])
    oa, *_ = a.step(u)
    ob, *_ = b.step(u)
    assert np.array_equal(oa["image"], ob["image"]) and np.array_equal(oa["state"], ob["state"])
