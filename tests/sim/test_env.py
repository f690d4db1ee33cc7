"""The gymnasium environment, its vectorized form and the Observation helper."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import GrayscaleObservation, ResizeObservation
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from attclf import ENV_ID
from attclf.control import Controller, Observation
from attclf.errors import UserError
from attclf.road import Road, RoadConfig
from attclf.sim import (
    CameraConfig,
    EnvConfig,
    LaneKeepingEnv,
    ResetNeeded,
    ResetOptionError,
    to_observation,
)
from attclf.sim.core import REWARD_TERMS, cached_road
from attclf.sim.env import EnvConfigError
from attclf.sim.inputs import ActionError

SMALL = CameraConfig(height=24, width=60)


def small(**kw):
    return EnvConfig(camera=SMALL, **kw)


@pytest.mark.parametrize("obs_mode", ["dict", "image", "state"])
def test_gymnasium_and_sb3_env_checkers_pass(obs_mode):
    env = gym.make(ENV_ID, config=small(), obs_mode=obs_mode, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checkers' advice to normalise the action box
        check_env(env.unwrapped)
        sb3_check_env(LaneKeepingEnv(small(), obs_mode=obs_mode), warn=False)


def test_render_follows_the_render_mode():
    env = LaneKeepingEnv(small())
    env.reset(seed=0)
    assert env.render() is None
    env = LaneKeepingEnv(small(), render_mode="rgb_array", obs_mode="state")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert obs.shape == (5,) and frame.shape == (24, 60, 3) and frame.dtype == np.uint8 and frame.std() > 5


def test_image_mode_takes_the_standard_image_wrappers():
    env = GrayscaleObservation(ResizeObservation(LaneKeepingEnv(small(), obs_mode="image"), (12, 30)))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12, 30) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    obs, *_ = env.step(np.zeros(2))
    assert obs.shape == (12, 30) and obs.std() > 1
    state_env = LaneKeepingEnv(small(), obs_mode="state")
    obs, _ = state_env.reset(seed=0)
    assert obs.shape == (5,) and state_env.observation_space.contains(obs)
    with pytest.raises(ValueError, match="obs_mode"):
        LaneKeepingEnv(small(), obs_mode="pixels")


def test_spaces_and_info():
    env = LaneKeepingEnv(small())
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (24, 60, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (5,) and obs["state"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for key in ("s", "x", "kappa", "world_pose", "t", "interventions", "scene", "road_seed"):
        assert key in info
    assert "road" not in info and env.road is cached_road(info["road_seed"], env.config.road)
    x = info["x"]
    assert abs(x[1]) <= 1.5 and abs(x[2]) <= 0.3 and 7.0 <= x[3] <= 9.0
    np.testing.assert_allclose(obs["state"][:4], x[1:5], rtol=1e-6, atol=1e-6)
    assert {"time", "weather", "season", "center_line", "glare"} <= set(info["scene"])


def _rollout(seed, steps=4):
    env = LaneKeepingEnv(small())
    obs, _info = env.reset(seed=seed)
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
    env.reset(seed=0, options={"v": 14.0, "delta": 0.74})
    _, _, _, _, info = env.step(np.array([7.0 + 5e-7, -1.0 - 5e-7]))
    np.testing.assert_array_equal(info["u_applied"], [7.0, -1.0])  # moved onto the box


def test_options_termination_and_intervention():
    opts = {"road": Road.straight(), "state": [5.0, 1.9, 0.3, 8.0, 0.0]}
    env = LaneKeepingEnv(small(render=False))
    _obs, info = env.reset(seed=0, options=opts)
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
    env = LaneKeepingEnv(small(), road_in_info=True)
    obs, info = env.reset(seed=3)
    for _ in range(3):
        o = to_observation(obs, info)
        assert o.state[0] == info["s"] and o.t == info["t"]
        obs, _, _term, _trunc, info = env.step(ctrl.act(o))


def test_info_is_light_and_the_road_comes_on_request():
    env = LaneKeepingEnv(small(render=False))
    env.reset(seed=0)
    info = env.step(np.zeros(2))[-1]
    assert len(pickle.dumps(info)) < 10_000
    env = LaneKeepingEnv(small(render=False), road_in_info=True)
    _, info = env.reset(seed=0)
    assert isinstance(info["road"], Road) and info["road"] is env.road
    _, info = env.reset(seed=0, options={"road": Road.straight()})
    assert info["road_seed"] == -1 and to_observation({"state": np.zeros(5)}, info).road is info["road"]


def test_step_before_reset_and_after_the_episode_ended_raises():
    env = LaneKeepingEnv(small(render=False, max_steps=2))
    with pytest.raises(ResetNeeded, match="before reset"):
        env.step(np.zeros(2))
    env.reset(seed=0, options={"road": Road.straight(), "state": [5.0, 1.9, 0.3, 8.0, 0.0]})
    assert env.step(np.zeros(2))[2]  # terminated: left the lane
    for _ in range(2):
        with pytest.raises(ResetNeeded, match="episode ended"):
            env.step(np.zeros(2))
    env.reset(seed=0, options={"road": Road.straight(), "d": 0.0})
    assert not env.step(np.zeros(2))[3] and env.step(np.zeros(2))[3]  # truncated at max_steps
    with pytest.raises(UserError, match="episode ended"):
        env.step(np.zeros(2))
    env.reset(seed=1)
    env.step(np.zeros(2))


@pytest.mark.parametrize("options, match", [
    ({"d": float("nan")}, r"d must be finite, got nan"),
    ({"d": 5.0}, r"d = 5.0 must be within the road, \|d\| <= 2 m"),
    ({"mu": 10.0}, r"mu = 10.0 must be in \(-pi/2, pi/2\)"),
    ({"s": -5.0}, r"s = -5.0 must be in \[0, 500\) m"),
    ({"s": 1e9}, r"s = 1000000000.0 must be in \[0, 500\) m"),
    ({"v": 20.0}, r"v = 20.0 must be in \[0, 15\] m/s"),
    ({"delta": -0.8}, r"delta = -0.8 must be within"),
    ({"d": "1"}, r"d must be a number, got '1'"),
    ({"state": [0.0, 0.0, float("inf"), 8.0, 0.0]}, r"state must be 5 finite numbers"),
    ({"state": [600.0, 0.0, 0.0, 8.0, 0.0]}, r"s = 600.0 must be in"),
    ({"state": [0.0] * 5, "d": 1.0}, r"state fixes the whole start"),
    ({"road_seed": -3}, r"road_seed must be an int in \[0, 2\*\*63\), got -3"),
    ({"road_seed": 2**70}, r"road_seed must be an int in \[0, 2\*\*63\), got 1180591620717411303424$"),
    ({"scene_seed": 2**63}, r"scene_seed must be an int in \[0, 2\*\*63\)"),
    ("x", r"reset options must be a dict with keys from \['d', .*\], got str 'x'$"),
    ([("d", 1.0)], r"reset options must be a dict .*, got list"),
    ({"road": "straight"}, r"road must be an attclf.road.Road"),
    ({"speed": 3.0}, r"unknown reset options \['speed'\]"),
])
def test_bad_reset_options_raise_one_line_errors(options, match):
    env = LaneKeepingEnv(small(render=False))
    with pytest.raises(ResetOptionError, match=match) as err:
        env.reset(seed=0, options=options)
    assert isinstance(err.value, UserError) and isinstance(err.value, ValueError) and "\n" not in str(err.value)


def test_a_refused_reset_leaves_the_episode_as_it_was():
    env = LaneKeepingEnv(small(render=False, process_noise=(0.01, 0.01, 0.01, 0.01)))
    twin = LaneKeepingEnv(small(render=False, process_noise=(0.01, 0.01, 0.01, 0.01)))
    env.reset(seed=4)
    twin.reset(seed=4)
    with pytest.raises(ResetOptionError):
        env.reset(seed=5, options={"d": 9.0})
    for _ in range(3):
        a, b = env.step(np.array([0.1, 0.0]))[-1], twin.step(np.array([0.1, 0.0]))[-1]
        np.testing.assert_array_equal(a["x"], b["x"])


def test_reset_checks_s_against_the_given_road():
    env = LaneKeepingEnv(small(render=False, road=RoadConfig(length=100.0)))
    env.reset(seed=0, options={"s": 99.0})
    with pytest.raises(ResetOptionError, match=r"s = 150.0 must be in \[0, 100\)"):
        env.reset(seed=0, options={"s": 150.0})
    env.reset(seed=0, options={"road": Road.straight(300.0), "s": 150.0})


def test_config_dict_overrides_nested_and_dotted_keys():
    env = gym.make(ENV_ID, config={"camera": {"height": 24, "width": 60}, "road.width": 5.0, "process_noise": [0.0] * 4,
                                   "intervention": True}, obs_mode="state")
    c = env.unwrapped.config
    assert (c.camera.height, c.camera.width, c.road.width, c.intervention) == (24, 60, 5.0, True)
    assert c.process_noise == (0.0, 0.0, 0.0, 0.0) and c.scene == EnvConfig().scene
    assert LaneKeepingEnv(small(), max_steps=7).config.max_steps == 7  # keyword overrides of an EnvConfig


@pytest.mark.parametrize("config, match", [
    ({"camera": {"heigth": 32}}, r"^unknown config key EnvConfig\.camera\.heigth; CameraConfig fields are \["),
    ({"nope": 1}, r"^unknown config key EnvConfig\.nope;"),
    ({"road": {"width": "wide"}}, r"^config key EnvConfig\.road\.width must be a number, got 'wide'$"),
    ({"intervention": 1}, r"must be a bool, got 1$"),
    ({"dt": -1.0}, r"^config EnvConfig: EnvConfig\.dt must be positive, got -1\.0$"),
    ({"road_pool": -2}, r"road_pool must be a non-negative int"),
    ("camera", r"config must be an EnvConfig or a dict of overrides, got str"),
])
def test_bad_config_overrides_are_one_line_errors_naming_the_key(config, match):
    with pytest.raises(EnvConfigError, match=match) as err:
        gym.make(ENV_ID, config=config)
    assert isinstance(err.value, UserError) and "\n" not in str(err.value)


def test_normalized_actions_scale_to_the_physical_box():
    unit = LaneKeepingEnv(small(render=False, normalize_actions=True), obs_mode="state")
    phys = LaneKeepingEnv(small(render=False), obs_mode="state")
    assert unit.action_space.low.tolist() == [-1, -1] and unit.action_space.high.tolist() == [1, 1]
    assert phys.action_space.high.tolist() == [7, 1]
    unit.reset(seed=3)
    phys.reset(seed=3)
    for _ in range(3):
        a, b = unit.step(np.array([0.5, -0.25])), phys.step(np.array([3.5, -0.25]))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[-1]["u_applied"].tolist() == [3.5, -0.25]
    with pytest.raises(ActionError, match=r"u_a = 1.5 is outside the action box \[-1, 1\]"):
        unit.step(np.array([1.5, 0.0]))


def test_reward_terms_in_info_sum_to_the_reward():
    env = LaneKeepingEnv(small(render=False), obs_mode="state")
    _, info = env.reset(seed=0, options={"d": 1.0})
    assert set(info["reward_terms"]) == set(REWARD_TERMS)
    _, reward, *_, info = env.step(np.zeros(2))
    assert sum(info["reward_terms"].values()) == reward and 0 < info["reward_terms"]["centering"] < 1


def test_a_road_pool_keeps_its_roads_and_draws_from_them_only():
    env = LaneKeepingEnv(small(render=False, road_pool=3, road_pool_seed=40), obs_mode="state")
    seen = {}
    for k in range(12):
        _, info = env.reset(seed=k)
        seen.setdefault(info["road_seed"], env.road)
        assert env.road is seen[info["road_seed"]]  # built once, then reused
    assert set(seen) == {40, 41, 42}
    assert env.reset(options={"road_seed": 7})[1]["road_seed"] == 7  # an explicit seed still wins
    a, b = LaneKeepingEnv(small(render=False)), LaneKeepingEnv(small(render=False, road_pool=3))
    assert a.reset(seed=5)[1]["road_seed"] != b.reset(seed=5)[1]["road_seed"] < 3


def test_a_nan_or_unnumeric_action_is_one_line():
    env = LaneKeepingEnv(small(render=False), obs_mode="state")
    env.reset(seed=0)
    with pytest.raises(ActionError, match=r"^action must be finite, got \[nan, 0\.0\]$"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ActionError, match=r"^action must have shape \(2,\)"):
        env.step(np.zeros(3))


def test_sb3_has_no_action_space_advice_with_normalized_actions():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(LaneKeepingEnv(small(render=False, normalize_actions=True), obs_mode="state"), warn=True)
        normalized = [str(w.message) for w in caught if "action" in str(w.message).lower()]
        caught.clear()
        sb3_check_env(LaneKeepingEnv(small(render=False), obs_mode="state"), warn=True)
        physical = [str(w.message) for w in caught if "action" in str(w.message).lower()]
    assert not normalized and physical  # the physical box draws SB3's advice to normalise
