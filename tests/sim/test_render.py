"""The renderer: chunking and the thread-pool branch, its config, and no global torch state."""

import numpy as np
import pytest
import torch

from attclf.road import Road
from attclf.sim.camera import CameraConfig
from attclf.sim.render import Renderer
from attclf.sim.scene import SceneConfig, draw_scene

CAM = CameraConfig(height=24, width=60)


def _batch(n=7):
    roads = [Road.random(k) for k in range(3)]
    rr = [roads[k % 3] for k in (2, 0, 1, 0, 2, 1, 1)[:n]]  # interleaved: exercises the road sort
    ss = [draw_scene(40 + k, rr[k], SceneConfig(glare=k % 2 == 0)) for k in range(n)]
    rng = np.random.default_rng(3)
    return rr, ss, torch.tensor(rng.uniform(5, 200, n)), torch.tensor(rng.uniform(-1.5, 1.5, n)), \
        torch.tensor(rng.uniform(-0.3, 0.3, n)), torch.arange(n, dtype=torch.float32)


def test_thread_pool_gives_the_same_frames_as_one_thread():
    args = _batch()
    serial = Renderer(CAM, chunk=2, threads=1).render(*args)
    pooled = Renderer(CAM, chunk=2, threads=2).render(*args)
    whole = Renderer(CAM, chunk=16, threads=1).render(*args)
    assert serial.shape == (7, 24, 60, 3) and serial.dtype == torch.uint8
    assert serial.float().std() > 10  # real frames, not a constant image
    assert torch.equal(serial, pooled)  # same chunks, same ops: identical
    _assert_near(serial, whole)


def _assert_near(a, b):
    """Equal but for float rounding of batched matmuls over different batch sizes: at most one
    level at a rare pixel."""
    diff = (a.int() - b.int()).abs()
    assert int(diff.max()) <= 1 and float((diff > 0).float().mean()) < 1e-3


def test_frame_of_a_pose_does_not_depend_on_its_batch():
    rr, ss, s, d, mu, fr = _batch()
    full = Renderer(CAM, chunk=3).render(rr, ss, s, d, mu, fr)
    one = Renderer(CAM).render(rr[4:5], ss[4:5], s[4:5], d[4:5], mu[4:5], fr[4:5])
    _assert_near(full[4:5], one)


def test_render_leaves_torch_thread_settings_alone(monkeypatch):
    def refuse(n):
        raise AssertionError(f"render changed torch's thread count to {n}")

    rend = Renderer(CAM, chunk=2, threads=2)
    monkeypatch.setattr(torch, "set_num_threads", refuse)
    rend.render(*_batch())
    assert not hasattr(Renderer, "chunk") and not hasattr(Renderer, "threads")  # instance config only


@pytest.mark.parametrize("kw, match", [({"chunk": 0}, "chunk"), ({"threads": 1.5}, "threads"),
                                       ({"threads": True}, "threads"), ({"field_cell": -1.0}, "field_cell")])
def test_bad_renderer_config_raises(kw, match):
    with pytest.raises(ValueError, match=match):
        Renderer(CAM, **kw)
