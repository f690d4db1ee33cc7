"""One plant: the environment steps :func:`attclf.dynamics.plant_step`, as the rollouts do."""

import copy

import numpy as np
import torch

from attclf.dynamics import VehicleParams, plant_step
from attclf.evaluation.rollout import rollout, rollout_batch
from attclf.road import MultiRoadCurvature, Road
from attclf.sim import EnvConfig, LaneKeepingEnv, to_observation
from attclf.sim.core import LaneKeepingCore


class _Feedback:
    """Full throttle (into the speed limit) and a lane-keeping steering law."""

    def reset(self):
        pass

    def act(self, obs):
        d, mu, delta = obs.state[1], obs.state[2], obs.state[4]
        delta_ref = np.arctan(2.78 * obs.kappa) - 0.1 * d - 0.5 * mu  # curvature feedforward + feedback
        return np.clip(np.array([7.0, 5.0 * (delta_ref - delta)]), [-7, -1], [7, 1])


def test_env_and_rollout_agree_step_for_step():
    road = Road.random(5)
    x0 = np.array([3.0, 0.8, -0.1, 14.0, 0.05])
    traj = rollout(_Feedback(), road, x0, steps=40, dt=0.1)
    env = LaneKeepingEnv(EnvConfig(render=False, max_steps=40))
    obs, info = env.reset(seed=0, options={"road": road, "state": x0})
    ctrl, xs = _Feedback(), [info["x"]]
    for _ in range(40):
        obs, _, terminated, _, info = env.step(ctrl.act(to_observation(obs, info)))
        xs.append(info["x"])
        assert not terminated
    xs = np.stack(xs)
    assert xs.shape == traj.x.shape == (41, 5)
    assert (xs[:, 3] == 15.0).sum() > 10  # the speed limit holds the car, so it is compared too
    # rollout() looks the curvature up with Road.kappa (torch), the env with np.interp: the two
    # differ by an ulp, so equal to rounding here; bit for bit against rollout_batch below.
    np.testing.assert_allclose(xs, traj.x, rtol=0, atol=1e-12)


def test_vector_core_equals_batched_rollout_bit_for_bit():
    roads = [Road.random(k) for k in range(3)]
    x0 = torch.tensor([[0.0, 0.5, 0.1, 14.5, 0.7], [5.0, -0.3, 0.0, 0.3, -0.7], [1.0, 0.0, 0.2, 8.0, 0.0]],
                      dtype=torch.float64)

    def law(x, kappa):
        return torch.stack([7.0 * torch.sign(x[:, 3] - 7.5), torch.where(x[:, 4] >= 0, 1.0, -1.0)], dim=1)  # into the limits

    xs, us = rollout_batch(law, roads, x0, steps=20)
    assert (xs[:, :, 4].abs() == 0.75).any() and (xs[:, :, 3] == 15.0).any() and (xs[:, :, 3] == 0.0).any()
    core = LaneKeepingCore(3, EnvConfig(render=False))
    for i in range(3):
        core.reset_car(i, np.random.default_rng(i), {"road": roads[i], "state": x0[i].numpy()})
    for k in range(20):
        core.step(us[k].numpy())
        np.testing.assert_array_equal(core.x, xs[k + 1].numpy())


def test_process_noise_enters_plant_step_before_the_limits():
    cfg = EnvConfig(render=False, process_noise=(0.05, 0.02, 0.5, 0.3))
    core = LaneKeepingCore(1, cfg)
    road = Road.straight()
    core.reset_car(0, np.random.default_rng(4), {"road": road, "state": [0.0, 0.0, 0.0, 14.9, 0.74]})
    for _ in range(10):
        x, rng = torch.tensor(core.x.copy()), copy.deepcopy(core.rngs[0])
        noise = torch.zeros(1, 5, dtype=torch.float64)
        noise[0, 1:] = torch.from_numpy(rng.normal(0.0, 1.0, 4) * np.asarray(cfg.process_noise))
        u = np.array([[7.0, 1.0]])
        want = plant_step(x, torch.tensor(u), cfg.dt, MultiRoadCurvature([road]), VehicleParams(), noise=noise)
        core.step(u)
        np.testing.assert_array_equal(core.x, want.numpy())
        assert abs(core.x[0, 4]) <= 0.75 and core.x[0, 3] <= 15.0
