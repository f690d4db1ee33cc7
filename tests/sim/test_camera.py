"""Camera geometry and the projection-consistency of rendered frames."""

import math

import numpy as np
import pytest
import torch

from attclf.road import Road
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.field import road_field
from attclf.sim.render import Renderer
from attclf.sim.scene import SceneConfig, draw_scene


def test_ground_points_project_back_to_their_pixels():
    cam = Camera(CameraConfig(height=48, width=120))
    gp = cam.ground_points()
    pts = torch.stack([gp["x"], gp["y"], torch.zeros_like(gp["x"])], dim=-1)
    u, v, depth = cam.project_car(pts)
    rows = torch.arange(cam.horizon_row, 48, dtype=torch.float64)[:, None] + 0.5
    cols = torch.arange(120, dtype=torch.float64)[None, :] + 0.5
    near = gp["dist"] < cam.config.max_range * 0.9  # cut rays are not on their pixel
    assert bool((depth > 0).all())
    assert torch.allclose(u[near], cols.expand_as(u)[near], atol=1e-6)
    assert torch.allclose(v[near], rows.expand_as(v)[near], atol=1e-6)


def test_intrinsics_follow_field_of_view():
    cam = Camera(CameraConfig(width=160, hfov_deg=130.0))
    assert cam.fx == pytest.approx(80 / math.tan(math.radians(65)))
    # A point on the optical axis lands on the principal point.
    p = cam.position + 10 * cam.axes[0]
    u, v, _ = cam.project_car(p)
    assert float(u) == pytest.approx(cam.cx) and float(v) == pytest.approx(cam.cy)


def _clean_scene(road):
    return draw_scene(0, road, SceneConfig(randomize=False, object_density=0.0, camera_effects=False))


@pytest.mark.parametrize("road", [Road.straight(300.0), Road.arc(0.03, 300.0), Road.arc(-0.08, 300.0)],
                         ids=["straight", "left-arc", "sharp-right-arc"])
@pytest.mark.parametrize("pose", [(20.0, 0.0, 0.0), (40.0, 0.8, 0.1), (60.0, -1.2, -0.2)])
def test_lane_line_is_where_geometry_says(road, pose):
    """Project points of the right edge line (l = -w/2) through the camera from a known pose
    (s, d, mu): the rendered pixel there is line-bright, and the pixel's ground point reads
    back as the same road coordinates."""
    H, W = 96, 240
    cfg = CameraConfig(height=H, width=W)
    rend = Renderer(cfg)
    cam = rend.camera
    scene = _clean_scene(road)
    s0, d0, mu0 = pose
    img = rend.render([road], [scene], torch.tensor([s0]), torch.tensor([d0]), torch.tensor([mu0]))[0].numpy()
    X, Y, psi = (float(a) for a in road.to_world(*(torch.tensor(v, dtype=torch.float64) for v in pose)))
    half = 0.5 * road.width
    gp = cam.ground_points()
    lum = img.astype(float).mean(axis=-1)
    hits = 0
    rows = [gi for gi in range(gp["x"].shape[0]) if 4.0 <= float(gp["x"][gi, W // 2]) <= 15.0]
    for gi in rows[:: max(1, len(rows) // 8)]:
        ahead = float(gp["x"][gi, W // 2])
        i = gi + cam.horizon_row
        gx, gy = gp["x"][gi].numpy(), gp["y"][gi].numpy()
        wx = X + math.cos(psi) * gx - math.sin(psi) * gy
        wy = Y + math.sin(psi) * gx + math.cos(psi) * gy
        # Locate the crossing roughly with the renderer's field, then get exact road
        # coordinates there by road.to_curvilinear (Newton on the centerline), independently.
        _, l_field = road_field(road).lookup(torch.tensor(wx[None]), torch.tensor(wy[None]))
        rough = np.flatnonzero(np.diff(np.sign(l_field[0].numpy() + half)) != 0)
        if rough.size != 1 or not 10 <= rough[0] < W - 11:
            continue
        cols = np.arange(rough[0] - 3, rough[0] + 5)
        _, lat_c, _ = road.to_curvilinear(wx[cols], wy[cols], np.zeros(cols.size), s_hint=np.full(cols.size, s0 + ahead),
                                          window=20.0)
        lat = np.full(W, np.nan)
        lat[cols] = lat_c
        cross = np.flatnonzero(np.diff(np.sign(lat_c + half)) != 0)
        assert cross.size == 1
        k = int(cols[cross[0]])
        u_star = k + 0.5 + (-half - lat[k]) / (lat[k + 1] - lat[k])  # column of l = -w/2 [px]
        window = lum[i, k - 6: k + 7]
        peak = k - 6 + int(np.argmax(window))
        assert abs(peak + 0.5 - u_star) <= 1.0, f"line at column {peak}, geometry says {u_star:.2f} (row {i})"
        assert window.max() > np.median(window) + 15, f"no visible line in row {i}: {window}"
        # The renderer's own road coordinates of that pixel agree with the exact ones.
        _, l_rb = road_field(road).lookup(torch.tensor([[wx[k]]]), torch.tensor([[wy[k]]]))
        assert abs(float(l_rb) - lat[k]) < 0.01
        hits += 1
    assert hits >= 3


def test_render_is_deterministic_and_batched():
    road = Road.random(3)
    scenes = [draw_scene(k, road) for k in range(3)]
    rend = Renderer(CameraConfig(height=32, width=80))
    s, d, mu = torch.tensor([10.0, 50.0, 90.0]), torch.tensor([0.0, 1.0, -1.0]), torch.tensor([0.0, 0.1, -0.1])
    a = rend.render([road] * 3, scenes, s, d, mu)
    b = rend.render([road] * 3, scenes, s, d, mu)
    assert a.dtype == torch.uint8 and a.shape == (3, 32, 80, 3)
    assert torch.equal(a, b)
    for k in range(3):  # a batch renders each pose as if alone
        single = rend.render([road], [scenes[k]], s[k:k + 1], d[k:k + 1], mu[k:k + 1])
        assert torch.equal(single[0], a[k])


def test_render_rejects_bad_poses():
    road = Road.straight()
    rend = Renderer(CameraConfig(height=16, width=40))
    with pytest.raises(ValueError, match="non-finite"):
        rend.render([road], [_clean_scene(road)], torch.tensor([float("nan")]), torch.zeros(1), torch.zeros(1))


def test_camera_config_validation():
    with pytest.raises(ValueError, match="hfov_deg"):
        CameraConfig(hfov_deg=180.0)
    with pytest.raises(ValueError, match="height"):
        CameraConfig(height=4)


def test_large_image_size_supported():
    road = Road.straight()
    img = Renderer(CameraConfig(height=200, width=320)).render([road], [draw_scene(1, road)], torch.tensor([5.0]),
                                                                torch.zeros(1), torch.zeros(1))
    assert img.shape == (1, 200, 320, 3)
    assert np.ptp(img.numpy()) > 50
