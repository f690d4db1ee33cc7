"""The contact sheet of ``attclf contact-sheet``: a PNG grid of random camera frames, one random road, scene and
pose per cell; the last ``glare_rows`` rows use the sun-glare scenario. The factors of each
cell are printed, row by row."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from attclf.road import Road, RoadConfig
from attclf.sim.camera import CameraConfig
from attclf.sim.render import Renderer
from attclf.sim.scene import SceneConfig, draw_scene

# Frames rendered per call: one chunk is one step of the progress bar.
_CHUNK = 64


@dataclass(frozen=True)
class ContactSheetConfig:
    """Contact sheet of random scenes.

    Attributes:
        out: output PNG path.
        rows: grid rows.
        cols: grid columns.
        glare_rows: how many of the last rows show the sun-glare scenario.
        seed: base seed; cell ``k`` uses road and scene seeds derived from ``(seed, k)``.
        scale: integer upscaling of each frame (nearest neighbour) for viewing.
        camera: camera geometry.
        scene: scene randomization.
    """

    out: str = "contact_sheet.png"
    rows: int = 6
    cols: int = 4
    glare_rows: int = 1
    seed: int = 0
    scale: int = 2
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1 or not 0 <= self.glare_rows <= self.rows or self.scale < 1:
            raise ValueError(f"ContactSheetConfig needs rows, cols, scale >= 1 and 0 <= glare_rows <= rows, got {self}")


def make_sheet(cfg: ContactSheetConfig) -> tuple[np.ndarray, list[dict]]:
    """Render the grid; returns the image ``(rows*H', cols*W', 3)`` uint8 and cell factors."""
    n = cfg.rows * cfg.cols
    roads, scenes, poses = [], [], []
    glare_cfg = dataclasses.replace(cfg.scene, glare=True)
    for k in range(n):
        rng = np.random.default_rng([cfg.seed, k])
        road = Road.random(int(rng.integers(2**31)), RoadConfig())
        s = rng.uniform(10.0, 300.0)
        pose = (s, rng.uniform(-1.2, 1.2), rng.uniform(-0.2, 0.2))
        heading = float(road.centerline(torch.tensor(s, dtype=torch.float64))[2])
        glare = k >= (cfg.rows - cfg.glare_rows) * cfg.cols
        scenes.append(draw_scene(int(rng.integers(2**31)), road, glare_cfg if glare else cfg.scene, heading=heading))
        roads.append(road)
        poses.append(pose)
    p = torch.tensor(poses, dtype=torch.float64)
    renderer = Renderer(cfg.camera)
    # In chunks with a progress bar on a terminal: a 20 x 20 sheet takes tens of seconds.
    chunks = [range(i, min(i + _CHUNK, n)) for i in range(0, n, _CHUNK)]
    frames = np.concatenate([
        renderer.render([roads[k] for k in ks], [scenes[k] for k in ks], p[ks.start:ks.stop, 0],
                        p[ks.start:ks.stop, 1], p[ks.start:ks.stop, 2]).numpy()
        for ks in tqdm(chunks, desc="contact sheet", unit="chunk", disable=None)])
    frames = frames.repeat(cfg.scale, axis=1).repeat(cfg.scale, axis=2)
    H, W = frames.shape[1:3]
    gap = 2
    sheet = np.full((cfg.rows * (H + gap) - gap, cfg.cols * (W + gap) - gap, 3), 255, dtype=np.uint8)
    for k in range(n):
        r, c = divmod(k, cfg.cols)
        sheet[r * (H + gap): r * (H + gap) + H, c * (W + gap): c * (W + gap) + W] = frames[k]
    return sheet, [{**sc.factors, "d": round(pp[1], 2), "mu": round(pp[2], 2)} for sc, pp in zip(scenes, poses)]
