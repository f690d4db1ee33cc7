"""Scene randomization, the glare scenario and the contact-sheet command."""

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from attclf.commands.contact_sheet import main as contact_sheet
from attclf.road import Road
from attclf.sim.camera import CameraConfig
from attclf.sim.render import Renderer
from attclf.sim.scene import CENTER_STYLES, TIMES, SceneConfig, draw_scene


def test_same_seed_same_scene_and_factors_vary():
    road = Road.random(0)
    a, b = draw_scene(4, road), draw_scene(4, road)
    assert torch.equal(a.params, b.params) and torch.equal(a.objects, b.objects)
    scenes = [draw_scene(k, road) for k in range(60)]
    assert {s.factors["time"] for s in scenes} == set(TIMES)
    assert len({s.factors["center_line"] for s in scenes}) >= 5
    assert set(s.factors["center_line"] for s in scenes) <= set(CENTER_STYLES)


def test_glare_puts_a_low_sun_ahead_and_washes_out_the_image():
    road = Road.straight()
    glare = draw_scene(1, road, SceneConfig(glare=True), heading=0.0)
    assert glare.factors["glare"] and glare.factors["season"] == "winter"
    assert glare.values["sun_el"] < 0.15 and abs(glare.values["sun_az"]) < 0.4
    plain = draw_scene(1, road, SceneConfig(randomize=False))
    rend = Renderer(CameraConfig(height=32, width=80))
    z = torch.zeros(1)
    img_g = rend.render([road], [glare], torch.tensor([10.0]), z, z)[0].numpy()
    img_p = rend.render([road], [plain], torch.tensor([10.0]), z, z)[0].numpy()
    saturated = lambda im: float((im.min(axis=-1) >= 250).mean())  # noqa: E731
    assert saturated(img_g) > 0.05 and saturated(img_g) > 5 * saturated(img_p)


def test_without_lines_removes_the_lines_and_keeps_the_rest():
    from attclf.data.perception import lane_visibility
    from attclf.sim.scene import PARAM_SLICES

    road = Road.straight()
    plain = draw_scene(1, road, SceneConfig(randomize=False))  # dashed centre line, edge lines drawn
    bare = plain.without_lines()
    assert plain.values["edge_alpha"] == 1.0 and plain.values["center_alpha"] == 1.0
    assert bare.values["edge_alpha"] == bare.values["center_alpha"] == 0.0
    assert bare.factors["center_line"] == "none" and plain.factors["center_line"] == "dashed"
    assert lane_visibility(plain.describe())["visible"] and not lane_visibility(bare.describe())["visible"]
    changed = torch.nonzero(bare.params != plain.params).flatten().tolist()
    assert changed == sorted(PARAM_SLICES[k].start for k in ("edge_alpha", "center_alpha"))
    assert torch.equal(bare.objects, plain.objects)
    rend = Renderer(CameraConfig(height=32, width=80))
    z = torch.zeros(1)
    img_p = rend.render([road], [plain], torch.tensor([10.0]), z, z)[0].numpy().astype(float)
    img_b = rend.render([road], [bare], torch.tensor([10.0]), z, z)[0].numpy().astype(float)
    # The white lines are gone: the bare image is darker, on the road's rows only.
    assert img_b.sum() < img_p.sum() and np.abs(img_b - img_p)[:8].max() == 0
    single = next(s for s in (draw_scene(k, road) for k in range(200)) if s.factors["center_line"] == "single_lane")
    assert single.without_lines().factors["center_line"] == "single_lane"


def test_scene_config_validation():
    with pytest.raises(ValueError, match="p_time"):
        SceneConfig(p_time=(1.0, -1.0, 0.0))


def test_contact_sheet_command(tmp_path, capsys):
    out = tmp_path / "sheet.png"
    rc = contact_sheet(["--out", str(out), "--rows", "2", "--cols", "2", "--scale", "1",
                        "--camera.height", "24", "--camera.width", "60"])
    assert rc == 0
    img = iio.imread(out)
    assert img.shape == (2 * 24 + 2, 2 * 60 + 2, 3) and np.ptp(img) > 50
    assert "glare=True" in capsys.readouterr().out


@pytest.mark.parametrize("seed, glare, params_sum, n_objects, objects_sum", [
    (5, False, 521.1590566381346, 124, 51430.022576510906),
    (11, True, 1002.6422690844629, 116, 49722.28634805232),
])
def test_scenes_are_the_scenes_they_always_were(seed, glare, params_sum, n_objects, objects_sum):
    # Sums of draw_scene's float32 outputs as drawn with NumPy's own choice and clip: the
    # cheaper draws keep every value (a change here changes every seed-keyed frame).
    scene = draw_scene(seed, Road.random(0), SceneConfig(glare=glare), heading=0.2)
    assert float(scene.params.double().sum()) == params_sum and scene.objects.shape[0] == n_objects
    assert float(scene.objects.double().sum()) == objects_sum
