"""Obstacles on the road: drawn by seed, partly in the ego lane, rendered with depth, collisions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.road import Road, RoadConfig
from attclf.sim.camera import CameraConfig
from attclf.sim.obstacles import (
    ObstacleConfig,
    Obstacles,
    collides,
    draw_obstacles,
    relative,
    with_obstacles,
)
from attclf.sim.render import Renderer
from attclf.sim.scene import SceneConfig, draw_scene


def test_drawn_by_seed_and_partly_in_the_lane():
    road = Road.random(3, RoadConfig())
    a, b = draw_obstacles(7, road), draw_obstacles(7, road)
    assert np.array_equal(a.truths, b.truths) and a.kinds == b.kinds
    assert not np.array_equal(a.truths, draw_obstacles(8, road).truths)
    cfg = ObstacleConfig()
    for seed in range(40):
        obs = draw_obstacles(seed, road, cfg)
        inner = np.abs(obs.truths[:, 1]) - obs.truths[:, 3]  # the lane-side edge, |d| [m]
        assert len(obs) == cfg.count and np.all(np.diff(obs.truths[:, 0]) > 0)
        assert np.all(inner < 0.5 * road.width - cfg.intrusion[0] + 1e-9)  # reaches into the lane
        assert np.all(inner >= 0.5 * road.width - cfg.intrusion[1] - 1e-9)


def test_config_is_validated():
    with pytest.raises(ValueError, match="count"):
        ObstacleConfig(count=-1)
    with pytest.raises(ValueError, match="intrusion"):
        ObstacleConfig(intrusion=(2.0, 1.0))
    assert len(draw_obstacles(0, Road.straight(), ObstacleConfig(count=0))) == 0


def test_collision_and_relative_position():
    obs = Obstacles(np.array([[50.0, -1.5, 2.2, 0.9]]), ("car",), np.array([1.5]), np.array([[0.5, 0.1, 0.1]]))
    x = np.array([50.0, -1.5, 0.0, 8.0, 0.0])
    assert collides(x, obs).tolist() == [True]
    assert collides(x + np.array([0.0, 1.85, 0, 0, 0]), obs).tolist() == [False]  # beside it, 5 cm apart
    assert collides(x + np.array([-4.6, 0, 0, 0, 0]), obs).tolist() == [False]  # behind it
    assert collides(x + np.array([-4.4, 0, 0, 0, 0]), obs).tolist() == [True]
    np.testing.assert_allclose(relative(obs, np.array([40.0, 0.5, 0, 8, 0]))[0], [10.0, -2.0, 2.2, 0.9])


def test_rendered_with_depth_and_occlusion():
    """An obstacle ahead changes the frame where it stands, more when nearer, and hides the
    scene behind it; the scene without obstacles is unchanged by the obstacle draw."""
    road = Road.straight(300.0)
    obs = Obstacles(np.array([[60.0, -1.2, 2.2, 0.9]]), ("van",), np.array([2.4]), np.array([[0.8, 0.8, 0.8]]))
    scene = draw_scene(5, road, SceneConfig(randomize=False))
    with_obs = with_obstacles(scene, obs, road)
    assert with_obs.objects.shape[0] == scene.objects.shape[0] + 3 and scene.objects.shape[0] == draw_scene(
        5, road, SceneConfig(randomize=False)).objects.shape[0]
    r = Renderer(CameraConfig())
    changed = []
    for dist in (40.0, 15.0):
        s = torch.tensor([60.0 - dist], dtype=torch.float64)
        z = torch.zeros(1, dtype=torch.float64)
        plain = r.render([road], [scene], s, z, z)[0].numpy().astype(int)
        seen = r.render([road], [with_obs], s, z, z)[0].numpy().astype(int)
        diff = np.abs(seen - plain).sum(-1) > 30
        changed.append(int(diff.sum()))
        cols = np.nonzero(diff.any(0))[0]
        assert cols.size and cols.mean() > r.W / 2  # on the right (d < 0)
    assert changed[1] > 3 * changed[0] > 0
