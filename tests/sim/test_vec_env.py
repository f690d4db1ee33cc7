"""The vectorized environment, gymnasium's vector modes and forked workers."""

import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

from attclf import ENV_ID
from attclf.sim import (
    CameraConfig,
    EnvConfig,
    LaneKeepingVecEnv,
    ResetNeeded,
    ResetOptionError,
    to_observations,
)
from attclf.sim.inputs import ActionError

SMALL = CameraConfig(height=24, width=60)


def small(**kw):
    return EnvConfig(camera=SMALL, **kw)


def test_vector_env_batches_and_autoresets():
    venv = LaneKeepingVecEnv(3, small(max_steps=2))
    obs, infos = venv.reset(seed=5)
    assert obs["image"].shape == (3, 24, 60, 3) and obs["state"].shape == (3, 5)
    assert venv.observation_space.contains(obs)
    obs, rew, _term, trunc, infos = venv.step(np.zeros((3, 2)))
    obs, rew, _term, trunc, infos = venv.step(np.zeros((3, 2)))
    assert trunc.all()
    obs, rew, _term, trunc, infos = venv.step(np.zeros((3, 2)))  # next-step autoreset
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


def test_vector_env_obs_modes_and_step_before_reset():
    venv = LaneKeepingVecEnv(2, small(render=False), obs_mode="state")
    with pytest.raises(ResetNeeded, match="before reset"):
        venv.step(np.zeros((2, 2)))
    obs, infos = venv.reset(seed=0)
    assert obs.shape == (2, 5) and venv.observation_space.contains(obs)
    assert "road" not in infos and infos["road_seed"].shape == (2,)
    img = LaneKeepingVecEnv(2, small(), obs_mode="image", road_in_info=True)
    obs, infos = img.reset(seed=0)
    assert obs.shape == (2, 24, 60, 3) and len(infos["road"]) == 2
    with pytest.raises(ValueError, match="num_envs"):
        LaneKeepingVecEnv(0, small())


@pytest.mark.parametrize("mode", ["sync", "async", "vector_entry_point"])
def test_make_vec_in_every_mode(mode):
    env = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, config=small(render=False), obs_mode="state")
    try:
        if mode == "vector_entry_point":
            assert isinstance(env.unwrapped, LaneKeepingVecEnv)
        obs, infos = env.reset(seed=3)
        assert obs.shape == (2, 5)
        for _ in range(2):
            obs, reward, _terminated, _truncated, infos = env.step(np.zeros((2, 2), dtype=np.float32))
        assert obs.shape == (2, 5) and reward.shape == (2,) and np.all(np.isfinite(obs))
        assert np.asarray(infos["step"]).tolist() == [2, 2]
    finally:
        env.close()


# Run in a fresh interpreter, as a user would: import, build the vector env with the default
# (fork) start method, step. Workers render (their first frame builds a renderer: parallel
# torch work), which deadlocks if the parent had started torch's thread pool before forking.
_FORK_SCRIPT = textwrap.dedent("""
    import numpy as np
    import gymnasium as gym
    from stable_baselines3.common.vec_env import SubprocVecEnv
    import attclf
    from attclf.road import Road
    from attclf.sim import CameraConfig, EnvConfig

    cfg = EnvConfig(camera=CameraConfig(height=24, width=60))
    road = {"road": Road.straight(60.0)}  # a short road: its render field builds fast
    env = gym.vector.AsyncVectorEnv([lambda: gym.make(attclf.ENV_ID, config=cfg) for _ in range(2)])
    obs, _ = env.reset(seed=0, options=road)
    for _ in range(3):
        obs, *_ = env.step(np.zeros((2, 2), dtype=np.float32))
    assert obs["image"].shape == (2, 24, 60, 3) and obs["image"].std() > 5
    env.close()
    print("async ok", flush=True)
    venv = SubprocVecEnv([lambda: gym.make(attclf.ENV_ID, config=cfg) for _ in range(2)], start_method="fork")
    venv.set_options(road)
    venv.reset()
    for _ in range(3):
        obs, *_ = venv.step(np.zeros((2, 2), dtype=np.float32))
    assert obs["image"].shape == (2, 24, 60, 3)
    venv.close()
    print("sb3 ok", flush=True)
""")


def test_forked_workers_do_not_hang():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    env.pop("OMP_NUM_THREADS", None)  # torch's default thread pool, as for a user
    try:
        out = subprocess.run([sys.executable, "-c", _FORK_SCRIPT], env=env, capture_output=True, text=True, timeout=90)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"forked vector env hung (no result in 90 s); output so far: {exc.stdout!r}")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "async ok" in out.stdout and "sb3 ok" in out.stdout


def test_a_bad_action_of_one_car_is_one_short_line_naming_the_car():
    env = LaneKeepingVecEnv(5, small(render=False, road_pool=1), obs_mode="state")
    env.reset(seed=0)
    actions = np.zeros((5, 2))
    actions[3, 0] = np.nan
    with pytest.raises(ActionError, match=r"^action of car 3 must be finite, got \[nan, 0\.0\]$"):
        env.step(actions)
    actions[3, 0], actions[1, 1] = 0.0, 5.0
    with pytest.raises(ActionError, match=r"^action u_omega = 5\.0 is outside the action box \[-1, 1\] \(car 1\)$"):
        env.step(actions)


@pytest.mark.parametrize("options, match", [
    ("x", r"^reset options must be a dict with keys from \['per_env', 'reset_mask'\], got str 'x'$"),
    ({"mask": [True]}, r"^unknown reset options \['mask'\]"),
    ({"per_env": ["x", None]}, r"^reset options must be a dict"),
    ({"per_env": [{"road_seed": 2**70}, None]}, r"^reset option road_seed must be an int in \[0, 2\*\*63\)"),
])
def test_bad_vector_reset_options_are_one_line(options, match):
    env = LaneKeepingVecEnv(2, small(render=False), obs_mode="state")
    with pytest.raises(ResetOptionError, match=match):
        env.reset(seed=0, options=options)


def test_vector_infos_hold_the_reward_terms():
    env = LaneKeepingVecEnv(3, small(render=False, road_pool=2), obs_mode="state")
    env.reset(seed=1)
    _, reward, _, _, infos = env.step(np.zeros((3, 2)))
    np.testing.assert_array_equal(infos["reward_terms"]["centering"], reward)
