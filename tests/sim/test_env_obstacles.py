"""Obstacles in the environments: drawn per reset, rendered, in info, a collision ends the episode."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.control import Observation
from attclf.sim import (
    CameraConfig,
    EnvConfig,
    LaneKeepingEnv,
    LaneKeepingVecEnv,
    ResetNeeded,
    ResetOptionError,
)
from attclf.sim.env import EnvConfigError
from attclf.sim.observation import gate, to_observation, to_observations
from attclf.sim.obstacles import (
    ObstacleConfig,
    Obstacles,
    clearance,
    collides,
    draw_obstacles,
    relative,
)

SMALL = CameraConfig(height=24, width=60)
OBSTACLE_KEYS = {"obstacles", "obstacle_truths", "collision", "collisions", "clearance"}
SEEDS = {"road_seed": 3, "scene_seed": 3}


def env_with(obstacles=ObstacleConfig(), **kw) -> LaneKeepingEnv:
    return LaneKeepingEnv(EnvConfig(camera=SMALL, obstacles=obstacles, **kw), obs_mode="state")


def aimed_at(info: dict, j: int = 0, behind: float = 12.0) -> dict:
    """Reset options: the car ``behind`` m before obstacle ``j``, on its inner edge, aligned."""
    s_o, d_o, _, hw = info["obstacle_truths"][j]
    return {**SEEDS, "s": s_o - behind, "d": float(np.sign(d_o) * (abs(d_o) - hw)), "mu": 0.0, "delta": 0.0}


def test_each_reset_draws_the_obstacles_of_its_scene_seed_into_info():
    env = env_with()
    _, info = env.reset(seed=0, options=SEEDS)
    want = draw_obstacles(SEEDS["scene_seed"], env.road, ObstacleConfig())
    assert set(info) >= OBSTACLE_KEYS and len(want) == 2
    np.testing.assert_array_equal(info["obstacle_truths"], want.truths)
    np.testing.assert_array_equal(info["obstacles"], relative(want, info["x"]))
    assert info["clearance"] == pytest.approx(clearance(info["x"], want).min()) and info["clearance"] > 10
    assert not info["collision"] and info["collisions"] == 0 and info["scene"]["n_obstacles"] == 2
    _, again = env.reset(seed=1, options=SEEDS)  # another start, the same seeds: the same obstacles
    np.testing.assert_array_equal(again["obstacle_truths"], want.truths)
    _, other = env.reset(seed=0, options={**SEEDS, "scene_seed": 4})
    assert not np.array_equal(other["obstacle_truths"], want.truths)
    one = Obstacles(np.array([[30.0, 1.5, 2.0, 0.9]]), ("car",), np.array([1.5]), np.array([[0.5, 0.1, 0.1]]))
    _, given = env.reset(seed=0, options={**SEEDS, "obstacles": one})
    np.testing.assert_array_equal(given["obstacle_truths"], one.truths)
    with pytest.raises(ResetOptionError, match="obstacles must be an attclf.sim.obstacles.Obstacles"):
        env.reset(seed=0, options={"obstacles": one.truths})


def test_the_camera_sees_the_obstacle_ahead_larger_when_nearer():
    _, info = env_with().reset(seed=0, options=SEEDS)
    changed = []
    for behind in (25.0, 8.0):
        frames = []
        for obstacles in (None, ObstacleConfig()):
            env = LaneKeepingEnv(EnvConfig(obstacles=obstacles), render_mode="rgb_array", obs_mode="state")
            env.reset(seed=0, options=aimed_at(info, behind=behind))
            frames.append(env.render().astype(int))
        changed.append(int((np.abs(frames[1] - frames[0]).sum(-1) > 30).sum()))
    assert changed[1] > 2 * changed[0] > 0


@pytest.mark.parametrize("intervention", [False, True])
def test_a_collision_ends_the_episode_and_is_counted(intervention):
    env = env_with(intervention=intervention)
    _, info = env.reset(seed=0, options=SEEDS)
    _, info = env.reset(seed=0, options=aimed_at(info))
    hit = Obstacles(info["obstacle_truths"], ("car",) * 2, np.ones(2), np.zeros((2, 3)))
    for k in range(60):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        assert info["collision"] == terminated == bool(collides(info["x"], hit).any()), k
        if terminated:
            break
    assert terminated and not truncated and info["collisions"] == 1 and info["clearance"] == 0.0
    with pytest.raises(ResetNeeded, match="after the episode ended"):
        env.step(np.zeros(2))
    _, info = env.reset(seed=0, options=SEEDS)
    assert info["collisions"] == 0 and not info["collision"]


def test_a_car_that_leaves_the_lane_into_an_obstacle_is_not_put_back():
    env = env_with(intervention=True)
    kerb = Obstacles(np.array([[24.0, 2.3, 1.0, 0.5]]), ("car",), np.ones(1), np.zeros((1, 3)))  # past the edge
    env.reset(seed=0, options={**SEEDS, "obstacles": kerb, "state": [20.2, 1.95, 0.1, 8.0, 0.0]})
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["collision"] and info["x"][1] > 2.0 and info["interventions"] == 0


def test_an_environment_without_obstacles_is_unchanged():
    assert EnvConfig().obstacles is None
    plain, off = (LaneKeepingEnv(EnvConfig(camera=SMALL, obstacles=o), obs_mode="state")
                  for o in (None, ObstacleConfig(count=0)))
    (_, a), (_, b) = plain.reset(seed=0, options=SEEDS), off.reset(seed=0, options=SEEDS)
    assert not OBSTACLE_KEYS & set(a) and len(b["obstacle_truths"]) == 0 and b["clearance"] == np.inf
    assert a["scene"] == b["scene"]  # no obstacle: the same scene objects
    for _ in range(5):
        (_, a), (_, b) = (e.step(np.array([0.1, 0.05]))[::4] for e in (plain, off))
    np.testing.assert_array_equal(a["x"], b["x"])
    assert to_observation({"state": None}, a).obstacles is None
    with pytest.raises(ResetOptionError, match="unknown reset options \\['obstacles'\\]"):
        plain.reset(seed=0, options={"obstacles": Obstacles.none()})
    from attclf.data.config import GenerateConfig, PerceptionDataConfig
    from attclf.data.folder import stored_config

    # Datasets are identified by their stored configs, which build the environment without
    # obstacles unless GenerateConfig.obstacles is on (and only then store the field).
    for cfg in (GenerateConfig(), PerceptionDataConfig()):
        assert "obstacles" not in stored_config(cfg) and cfg.env_config().obstacles is None


def test_the_option_is_validated_and_takes_a_dict():
    assert LaneKeepingEnv({"obstacles": {"count": 1}}).config.obstacles == ObstacleConfig(count=1)
    assert LaneKeepingEnv({"obstacles": {}}).config.obstacles == ObstacleConfig()
    with pytest.raises(EnvConfigError, match="unknown config key EnvConfig.obstacles.size"):
        LaneKeepingEnv({"obstacles": {"size": 1}})
    with pytest.raises(ValueError, match="EnvConfig.obstacles must be an ObstacleConfig or None"):
        EnvConfig(obstacles=2)  # type: ignore[arg-type]


def test_the_vector_env_reports_obstacles_per_car_and_restarts_after_a_collision():
    single = env_with()
    _, info = single.reset(seed=0, options=SEEDS)
    venv = LaneKeepingVecEnv(2, EnvConfig(camera=SMALL, render=False, obstacles=ObstacleConfig()), obs_mode="state")
    _, infos = venv.reset(seed=[0, 1], options={"per_env": [aimed_at(info), SEEDS]})
    assert len(infos["obstacles"]) == 2 and infos["collision"].shape == (2,) and (infos["collisions"] == 0).all()
    np.testing.assert_array_equal(infos["obstacle_truths"][0], info["obstacle_truths"])
    views = to_observations({"state": np.zeros((2, 5)), "image": [None, None]}, infos)
    np.testing.assert_array_equal(views[0].obstacles, info["obstacle_truths"])
    for _ in range(60):
        _, _, terminated, _, infos = venv.step(np.zeros((2, 2)))
        if terminated[0]:
            break
    assert terminated.tolist() == [True, False] and infos["collisions"].tolist() == [1, 0]
    _, _, _, _, infos = venv.step(np.zeros((2, 2)))  # next-step autoreset of the car that crashed
    assert infos["step"][0] == 0 and infos["collisions"][0] == 0


def test_obstacle_truths_reach_state_controllers_only():
    truths = np.array([[30.0, 1.5, 2.0, 0.9]])
    one = Observation(state=np.arange(5.0), kappa=0.0, obstacles=truths)
    assert gate(one, "image").obstacles is None and gate(one, "oracle").obstacles is None
    assert gate(one, "state").obstacles is truths and gate(one, "full").obstacles is truths
    # the image barrier policy's +oracle probe: the true s, d, mu, kappa and obstacles, its own sensors
    probe = gate(one, "oracle-obstacles")
    assert probe.obstacles is truths and np.isfinite(probe.state).all() and probe.road is None
    batch = Observation(state=np.ones((2, 5)), kappa=np.zeros(2), road=[None] * 2, t=np.zeros(2),
                        obstacles=[truths, truths[:0]])  # type: ignore[arg-type]
    assert gate(batch, "image").obstacles is None and len(gate(batch, "state").obstacles) == 2
