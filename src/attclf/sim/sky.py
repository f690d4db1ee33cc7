"""Sky rows: horizon-to-zenith gradient, clouds and distant hills at the world azimuth, sun glow.

Rows above the camera's horizon row (see :mod:`attclf.sim.camera`), channels first
``(B, 3, hr, W)``. Clouds are two sinusoids in (azimuth, elevation), evaluated as a small matmul
of per-row and per-column bases (angle-sum identity).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from attclf.sim.batch import Params
from attclf.sim.camera import Camera
from attclf.sim.scene import PARAM_SLICES


class Sky:
    """The sky stage of one camera; per sky row / column maps precomputed."""

    def __init__(self, cam: Camera) -> None:
        self.hr, self.W = cam.horizon_row, cam.shape[1]
        hr, W = self.hr, self.W
        elev = torch.asin(cam.rays[:, W // 2, 2].clamp(-1, 1))
        self.sky_elev = elev[:hr].float()
        self.sky_t = (elev[:hr].clamp(min=0) / (math.pi / 2)).sqrt().float()
        r = cam.rays[hr - 1 if hr > 0 else 0]
        self.col_az = torch.atan2(r[:, 1], r[:, 0]).float()
        el = self.sky_elev[:, None]
        # sin(3 az + 9 el + a) + sin(7 az - 17 el + b) with the angle-sum identity: rows carry
        # cos/sin of the elevation terms (and the fade towards the zenith), columns the rest.
        fade = (1 - self.sky_t)[:, None]
        self.cloud_rows = torch.cat([torch.cos(9 * el), torch.sin(9 * el), torch.cos(17 * el), -torch.sin(17 * el)],
                                    dim=1) * fade  # (hr, 4)

    def __call__(self, p: Params, psi: Tensor, cos_sun: Tensor, out: Tensor | None = None) -> Tensor:
        """Sky rows ``(B, 3, hr, W)``, written to ``out`` when given (the frame's sky rows: no
        copy); ``cos_sun (B, hr*W)``."""
        hr, W = self.hr, self.W
        t = self.sky_t[None, None, :, None]
        hor = p["sky_horizon"][:, :, None, None]
        sky = torch.lerp(hor, p["sky_zenith"][:, :, None, None], t)  # (B, 3, hr, 1)
        az_w = self.col_az[None, :] + psi[:, None]  # (B, W) world azimuth of each column
        ph = p["cloud_phase"]
        a3, a7 = 3 * az_w + ph[:, 0:1], 7 * az_w + ph[:, 1:2]
        cols = torch.stack([torch.sin(a3), torch.cos(a3), torch.sin(a7), torch.cos(a7)], dim=1)  # (B, 4, W)
        clouds = torch.matmul(self.cloud_rows, cols.mul_(p["cloud_amp"][:, :, None])).clamp_(min=0)  # (B, hr, W)
        out = torch.add(sky, clouds[:, None], out=out)
        glow = np.flatnonzero((p.np[:, PARAM_SLICES["sun_disc"].start] > 0) & (cos_sun.amax(dim=1) > 0.95).numpy())
        if glow.size:
            g = torch.from_numpy(glow)
            rgb = (p["sun_disc"] * p["sun_rgb"])[g]
            out[g] += torch.bmm(rgb[:, :, None], sun_glow(cos_sun[g])[:, None]).view(-1, 3, hr, W)
        # Hills: a silhouette at the horizon whose height is periodic in world azimuth.
        hp = p["hill_phase"]
        top = p["hill_el"] + p["hill_amp"] * (torch.sin(2 * az_w + hp[:, 0:1]) + 0.5 * torch.sin(5 * az_w + hp[:, 1:2])
                                              + 0.25 * torch.sin(13 * az_w + hp[:, 2:3]))
        hill = torch.sub(top[:, None, :], self.sky_elev[None, :, None]).mul_(400.0).clamp_(0, 1)[:, None]  # (B,1,hr,W)
        hill_rgb = (p["hill_rgb"] * (0.6 + 0.4 * p["sun_disc"]))[:, :, None, None]
        return out.lerp_(hill_rgb.expand_as(out), hill)


def sun_glow(cos_sun: Tensor) -> Tensor:
    """Sky brightening around the sun: a wide halo and a small disc (polynomial, no exp:
    exp of large negative arguments hits slow denormals on CPU)."""
    halo = (cos_sun - 0.95).clamp(min=0) * 20
    disc = (cos_sun - 0.9995).clamp(min=0) * 2000
    return 0.6 * halo * halo + 3.0 * disc.clamp(max=1)
