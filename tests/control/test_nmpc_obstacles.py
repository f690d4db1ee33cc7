"""The NMPC expert with collision rows: it drives past parked cars and cones without touching
them, and without obstacles its problem is the lane-keeping one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.control.base import Observation
from attclf.control.nmpc import NMPCController
from attclf.control.nmpc_config import NMPCConfig
from attclf.dynamics import plant_step
from attclf.road import Road, RoadConfig
from attclf.sim.obstacles import collides, draw_obstacles

AVOIDING = NMPCConfig(max_obstacles=2, d_max=3.0, w_d=20.0, wN_d=20.0, w_v=5.0, wN_v=5.0, obstacle_margin=0.5)


@pytest.mark.parametrize("seed", [1, 5])
def test_passes_obstacles_without_collision(seed):
    road = Road.random(seed, RoadConfig())
    obstacles = draw_obstacles(seed, road)
    ctrl = NMPCController(AVOIDING)
    x = torch.tensor([0.0, 0.0, 0.0, 8.0, 0.0], dtype=torch.float64)
    dodged = 0.0
    for _ in range(200):
        u = ctrl.act(Observation(state=x.numpy(), kappa=float(road.kappa_np(x[0].item())), road=road,
                                 obstacles=obstacles.truths))
        x = plant_step(x, torch.as_tensor(u), AVOIDING.dt, road.kappa)
        assert not collides(x.numpy(), obstacles).any()
        near = np.abs(obstacles.truths[:, 0] - float(x[0])) < obstacles.truths[:, 2] + 2.3
        if near.any():
            dodged = max(dodged, float(abs(x[1])))
    assert float(x[0]) > obstacles.truths[:, 0].max() + 10  # past both
    assert dodged > 0.3  # it moved aside beside them, it did not pass through
    assert ctrl.counters.failures <= 10


def test_without_obstacles_in_view_the_slots_are_out_of_reach():
    ctrl = NMPCController(AVOIDING)
    x = np.array([200.0, 0.0, 0.0, 8.0, 0.0])
    passed = np.array([[50.0, 1.5, 2.2, 0.9]])  # far behind the car
    slots = ctrl._obstacle_slots(x, passed).reshape(-1, 4)
    assert np.all(slots[:, 0] < -1e3)
    ahead = np.array([[300.0, 1.5, 2.2, 0.9], [250.0, -1.5, 2.2, 0.9], [400.0, 0.0, 1.0, 1.0]])
    slots = ctrl._obstacle_slots(x, ahead).reshape(-1, 4)
    assert slots[:, 0].tolist() == [250.0, 300.0]  # the two nearest ahead, nearest first
    with pytest.raises(ValueError, match="obstacles"):
        ctrl._obstacle_slots(x, np.array([[1.0, np.nan, 1.0, 1.0]]))


@pytest.mark.parametrize("field, value", [("max_obstacles", -1), ("obstacle_margin", -0.1), ("d_max", -1.0)])
def test_obstacle_config_is_validated(field, value):
    with pytest.raises(ValueError, match=field):
        NMPCConfig(**{field: value})
