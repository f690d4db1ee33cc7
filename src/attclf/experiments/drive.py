"""One closed-loop drive of a controller in one scene, saved as a video (``attclf drive``).

Each frame is the camera image the controller saw (upscaled ``scale`` times, nearest
neighbour) above a strip of gauges: lateral offset ``d`` [m], heading error ``mu`` [rad],
the controls ``u_a`` [m/s^2] and ``u_omega`` [rad/s], the interventions so far and, when
the policy exposes them, its attention ``k1, k2, c1`` and its own estimate of ``d``. A red
border marks a step that ended in an intervention. GIF (imageio + Pillow); MP4 when the
path ends in ``.mp4`` and imageio-ffmpeg is installed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from attclf import atomic
from attclf.evaluation import (
    DEFAULT_UP_SAMPLES,
    HELDOUT_SEED,
    ControllerSpec,
    EvaluationError,
    SuiteConfig,
    build_controller,
    check_specs,
    make_env,
    parse_controllers,
    run_episode,
)
from attclf.evaluation.controllers import attention_of, estimate_of
from attclf.evaluation.suite import Scenario
from attclf.experiments.config import MAX_UNCERTAINTY_SAMPLES
from attclf.experiments.threads import torch_threads

STRIP_PX = 26  # gauge strip height per camera-height unit of scale 1 (scaled below)
_RED, _WHITE, _GREY, _BG = (220, 40, 40), (235, 235, 235), (110, 110, 110), (24, 24, 28)


@dataclass(frozen=True)
class DriveConfig:
    """One drive.

    Attributes:
        seed: environment seed of the episode (the suite's episode i is seed 1000000 + i).
        scenario: as in attclf evaluate: normal, sun-glare, imperfect or obstacles.
        steps: control steps.
        output: video path (.gif; .mp4 needs imageio-ffmpeg).
        scale: integer upscaling of the camera image (2-3 keeps files small).
        frame_stride: keep every k-th frame (the video still plays in real time; 300 steps at
            scale 2, stride 2 are about 3.6 MB, at scale 3, stride 1 about 12 MB).
        uncertainty: samples N of uncertainty propagation for a bare "+up" suffix.
    """

    seed: int = HELDOUT_SEED
    scenario: Scenario = "normal"
    steps: int = 300
    output: str = "drive.gif"
    scale: int = 2
    frame_stride: int = 2
    uncertainty: int = DEFAULT_UP_SAMPLES

    def __post_init__(self) -> None:
        SuiteConfig(episodes=1, seed=self.seed, steps=self.steps, scenario=self.scenario)  # validates those
        if Path(self.output).suffix.lower() not in (".gif", ".mp4"):
            raise ValueError(f"DriveConfig.output must end in .gif or .mp4, got {self.output!r}")
        if not (isinstance(self.scale, int) and 1 <= self.scale <= 8):
            raise ValueError(f"DriveConfig.scale must be an int in [1, 8], got {self.scale!r}")
        if not (isinstance(self.frame_stride, int) and self.frame_stride >= 1):
            raise ValueError(f"DriveConfig.frame_stride must be an int >= 1, got {self.frame_stride!r}")
        if not (isinstance(self.uncertainty, int) and 1 <= self.uncertainty <= MAX_UNCERTAINTY_SAMPLES):
            raise ValueError(f"DriveConfig.uncertainty must be an int in [1, {MAX_UNCERTAINTY_SAMPLES}], "
                             f"got {self.uncertainty!r}")


def _bar(draw, x: int, y: int, w: int, h: int, value: float, lo: float, hi: float, text: str,
         centred: bool = True) -> None:
    """A labelled horizontal bar for ``value`` on ``[lo, hi]`` (the bar stops at the ends; the
    label shows the true value)."""
    draw.rectangle((x, y, x + w, y + h), outline=_GREY)
    frac = (min(max(value, lo), hi) - lo) / (hi - lo)
    origin = x + (w * (0 - lo) / (hi - lo) if centred else 0)
    end = x + w * frac
    colour = _RED if (value < lo or value > hi) else (90, 170, 250)
    draw.rectangle((min(origin, end), y + 1, max(origin, end), y + h - 1), fill=colour)
    if centred:
        draw.line((origin, y, origin, y + h), fill=_WHITE)
    draw.text((x + w + 4, y - 1), text, fill=_WHITE)


def render_frame(image: np.ndarray, scale: int, state: np.ndarray, u: np.ndarray, t: float, interventions: int,
                 intervened: bool = False, attention: tuple[float, float, float] | None = None,
                 estimate: tuple[float, float] | None = None, title: str = "") -> np.ndarray:
    """One video frame ``(scale*H + strip, scale*W, 3)`` uint8.

    Args:
        image: camera frame ``(H, W, 3)`` uint8.
        state: ``(s, d, mu, v, delta)`` the control was computed from.
        u: the control ``(u_a, u_omega)``.
        attention: ``(k1, k2, c1)`` or None; estimate: the policy's ``(d_hat, mu_hat)`` or None.
    """
    from PIL import Image, ImageDraw

    big = np.repeat(np.repeat(np.asarray(image, dtype=np.uint8), scale, axis=0), scale, axis=1)
    H, W = big.shape[:2]
    strip_h = 4 * 14 + 8
    canvas = Image.new("RGB", (W, H + strip_h), _BG)
    canvas.paste(Image.fromarray(big), (0, 0))
    draw = ImageDraw.Draw(canvas)
    if intervened:
        draw.rectangle((0, 0, W - 1, H - 1), outline=_RED, width=max(2, scale))
    _, d, mu, v, _ = (float(x) for x in state)
    draw.rectangle((0, 0, W - 1, 13), fill=_BG)  # keeps the title readable over a bright sky
    draw.text((4, 1), f"{title} | {t:.1f} s | {v:.1f} m/s | interventions {interventions}", fill=_WHITE)
    col_w = W // 2
    bw = max(40, col_w - 100)
    y0 = H + 4
    rows_left = [(d, -2.0, 2.0, f"d {d:+.2f} m"), (mu, -0.5, 0.5, f"mu {mu:+.3f} rad"),
                 (float(u[1]), -1.0, 1.0, f"u_w {u[1]:+.2f} rad/s"), (float(u[0]), -7.0, 7.0, f"u_a {u[0]:+.2f}")]
    for k, (val, lo, hi, text) in enumerate(rows_left):
        _bar(draw, 4, y0 + 14 * k, bw, 9, val, lo, hi, text)
    x1 = col_w + 4
    if attention is not None:
        for k, (name, val) in enumerate(zip(("k1", "k2", "c1"), attention)):
            _bar(draw, x1, y0 + 14 * k, bw, 9, val, 0.0, 2.0, f"{name} {val:.2f}", centred=False)
    else:
        draw.text((x1, y0), "attention: none (not an att-CLF)", fill=_GREY)
    if estimate is not None:
        _bar(draw, x1, y0 + 42, bw, 9, estimate[0], -2.0, 2.0, f"d_hat {estimate[0]:+.2f}")
    return np.asarray(canvas)


def drive(spec: ControllerSpec | str, seed: int = HELDOUT_SEED, scenario: Scenario = "normal", steps: int = 300,
          path: str | Path = "drive.gif", scale: int = 2, frame_stride: int = 2) -> Path:
    """Drive ``spec`` for ``steps`` steps in the episode ``seed`` of ``scenario``; save a video.

    The episode is the suite's (intervention mode, same seeding), so seed ``1000000 + i`` is
    episode i of ``attclf evaluate``. ``spec`` may be a bare name for nmpc or clf.

    Returns:
        the video path.
    """
    if isinstance(spec, str):
        spec = parse_controllers([spec])[0]
    cfg = DriveConfig(seed=seed, scenario=scenario, steps=steps, output=str(path), scale=scale,
                      frame_stride=frame_stride)
    suite = SuiteConfig(episodes=1, seed=seed, steps=steps, scenario=scenario)
    if spec.base == "nmpc" and suite.obstacles is not None and not spec.obstacle_slots:
        spec = replace(spec, obstacle_slots=suite.obstacles.count)  # as attclf evaluate gives it
    path = Path(path)
    writer_kwargs = _writer(path, suite.env_config(render=True).dt * frame_stride)
    # The folder before the episode: an unwritable output fails before any work is done.
    path.parent.mkdir(parents=True, exist_ok=True)
    cam = suite.env_config(render=True).camera
    check_specs([spec], (cam.height, cam.width))
    frames: list[np.ndarray] = []
    counter: dict[str, Any] = {"interventions": 0}  # and "last": the step not yet drawn

    def on_step(k, obs, info, u, controller):
        counter["last"] = (k, obs["image"], info, u, attention_of(controller), estimate_of(controller))

    def hook(k, obs, info, u, controller):
        # Draw a frame once the step's outcome (intervention or not) is known: at the next call
        # or after the episode, so the red border lands on the frame that caused it.
        if "last" in counter:
            _emit(intervened=int(info["interventions"]) > counter["interventions"])
            counter["interventions"] = int(info["interventions"])
        on_step(k, obs, info, u, controller)

    def _emit(intervened: bool) -> None:
        k, image, info, u, att, est = counter["last"]
        if k % frame_stride == 0:
            frames.append(render_frame(image, cfg.scale, info["x"], u, info["t"], counter["interventions"]
                                       + int(intervened), intervened, att, est, title=spec.name))

    with torch_threads(1):
        env = make_env(suite, render=True)
        controller = build_controller(spec)
        rec = run_episode(controller, env, seed, on_step=hook)
        _emit(intervened=rec["interventions"] > counter["interventions"])
    import imageio.v3 as iio

    if writer_kwargs["extension"] == ".gif":  # encoded in memory: a full disk is one error of ours
        atomic.write_bytes(path, iio.imwrite("<bytes>", np.stack(frames), **writer_kwargs))
    else:
        with atomic.atomic_path(path) as tmp:
            iio.imwrite(tmp, np.stack(frames), **writer_kwargs)
    return path


def _writer(path: Path, frame_dt: float) -> dict:
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as exc:
            raise EvaluationError(f"{path}: MP4 needs the imageio-ffmpeg package, which is not installed; "
                                  f"write a .gif instead") from exc
        return {"extension": ".mp4", "fps": 1.0 / frame_dt}
    return {"extension": ".gif", "duration": frame_dt * 1000.0, "loop": 0}
