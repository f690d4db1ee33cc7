"""attclf drive: a short drive becomes a readable GIF; frames carry the gauges."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.commands.drive import main as drive_main
from attclf.evaluation import EvaluationError, parse_controllers
from attclf.experiments.drive import drive, render_frame
from attclf.policies import PolicyConfig, build_policy
from attclf.policies.checkpoint import save_checkpoint


def test_drive_writes_a_readable_gif(tmp_path):
    import imageio.v3 as iio

    path = drive("clf", seed=1_000_003, steps=6, path=tmp_path / "clf.gif", scale=2, frame_stride=1)
    frames = iio.imread(path)
    assert frames.shape[0] == 6 and frames.shape[2] == 2 * 160 and frames.shape[1] > 2 * 64
    assert frames.std() > 5  # a picture, not a blank


def test_drive_an_att_clf_with_attention_and_cli(tmp_path, capsys):
    import imageio.v3 as iio

    torch.manual_seed(0)
    ckpt = tmp_path / "att.pt"
    save_checkpoint(ckpt, build_policy(PolicyConfig(kind="att_clf_image")))
    out = tmp_path / "att.gif"
    assert drive_main(["--controller", "att-clf-image", "--checkpoint", str(ckpt), "--steps", "4",
                           "--frame-stride", "2", "--scenario", "sun-glare", "--output", str(out)]) == 0
    assert iio.imread(out).shape[0] == 2 and "wrote" in capsys.readouterr().out


def test_frame_layout_and_bad_input(tmp_path):
    image = np.full((64, 160, 3), 100, dtype=np.uint8)
    state = np.array([0.0, 0.3, -0.05, 8.0, 0.0])
    plain = render_frame(image, 3, state, np.array([0.1, -0.2]), 1.0, 0)
    att = render_frame(image, 3, state, np.array([0.1, -0.2]), 1.0, 1, intervened=True, attention=(0.5, 0.1, 0.3),
                       estimate=(0.25, -0.04))
    assert plain.shape == att.shape and plain.shape[:2][1] == 480 and plain.dtype == np.uint8
    assert not np.array_equal(plain, att)
    assert (plain[20:190, 20:460] == 100).all()  # camera pixels untouched below the title band
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(EvaluationError, match="imageio-ffmpeg"):
            drive(parse_controllers(["clf"])[0], steps=2, path=tmp_path / "x.mp4")
    with pytest.raises(ValueError, match=".gif or .mp4"):
        drive("clf", steps=2, path=tmp_path / "x.avi")


class _HardLeft:
    """Full steering rate every step: the car leaves the lane within a few seconds."""

    def reset(self) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return np.array([0.0, 1.0])


def test_red_border_marks_the_frames_whose_step_ended_in_an_intervention(tmp_path, monkeypatch):
    import sys

    from attclf.evaluation.episode import make_env, run_episode
    from attclf.evaluation.suite import SuiteConfig

    drive_mod = sys.modules[drive.__module__]  # the package re-exports the function under the module's name
    seed, steps = 1_000_002, 40
    flags: list[bool] = []
    real_render = drive_mod.render_frame

    def spy(*args, **kwargs):
        flags.append(bool(args[6] if len(args) > 6 else kwargs.get("intervened", False)))
        return real_render(*args, **kwargs)

    monkeypatch.setattr(drive_mod, "build_controller", lambda spec: _HardLeft())
    monkeypatch.setattr(drive_mod, "render_frame", spy)
    drive("clf", seed=seed, steps=steps, path=tmp_path / "left.gif", scale=1, frame_stride=1)
    rec = run_episode(_HardLeft(), make_env(SuiteConfig(episodes=1, seed=seed, steps=steps), render=False), seed,
                      record=True)
    expected = [bool(x) for x in rec["trajectory"]["intervened"]]
    assert any(expected) and flags == expected
