"""Pinhole front camera fixed to the car.

Frames (all right-handed, metres):

* **car frame**: origin at the centre of gravity on the ground, ``x`` forward along the
  heading ``psi``, ``y`` to the left, ``z`` up.
* **camera**: mounted ``forward_offset`` ahead of the CG at ``mount_height``, pitched down by
  ``pitch_deg``, no roll, no yaw. Optical axis ``f = (cos p, 0, -sin p)``, image right
  ``r = (0, -1, 0)``, image down ``dn = (-sin p, 0, -cos p)`` in the car frame.

Pixel ``(row i, column j)`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)``; a car-frame
point ``q`` relative to the camera centre projects to ``u = cx + fx (q.r)/(q.f)``,
``v = cy + fy (q.dn)/(q.f)`` with square pixels ``fx = fy = (W/2) / tan(hfov/2)``.

Because there is no roll and no yaw, the ray elevation depends on the row only: every row
below the horizon meets the ground on a line of constant forward distance. The renderer
uses this to split the image into sky rows and ground rows once per camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class CameraConfig:
    """Front camera geometry.

    Attributes:
        height: image height [px].
        width: image width [px].
        hfov_deg: horizontal field of view [deg]; the paper's camera has a 130 deg lens.
        pitch_deg: downward pitch of the optical axis [deg].
        mount_height: camera height above the ground [m].
        forward_offset: camera position ahead of the centre of gravity [m].
        max_range: ground farther than this is drawn as horizon haze [m].
    """

    height: int = 64
    width: int = 160
    hfov_deg: float = 130.0
    pitch_deg: float = 12.0
    mount_height: float = 1.5
    forward_offset: float = 0.5
    max_range: float = 150.0

    def __post_init__(self) -> None:
        if not (isinstance(self.height, int) and isinstance(self.width, int) and 8 <= self.height <= 1024
                and 8 <= self.width <= 2048):
            raise ValueError(f"CameraConfig needs integer height in [8, 1024] and width in [8, 2048], "
                             f"got {self.height!r} x {self.width!r}")
        if not 10.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"CameraConfig.hfov_deg must be in [10, 170] for a pinhole, got {self.hfov_deg!r}")
        if not -30.0 <= self.pitch_deg <= 60.0:
            raise ValueError(f"CameraConfig.pitch_deg must be in [-30, 60], got {self.pitch_deg!r}")
        if not (0.2 <= self.mount_height <= 5.0):
            raise ValueError(f"CameraConfig.mount_height must be in [0.2, 5] m, got {self.mount_height!r}")
        if not math.isfinite(self.forward_offset):
            raise ValueError(f"CameraConfig.forward_offset must be finite, got {self.forward_offset!r}")
        if not self.max_range > 10.0:
            raise ValueError(f"CameraConfig.max_range must exceed 10 m, got {self.max_range!r}")


class Camera:
    """Intrinsics, extrinsics and per-pixel rays of one :class:`CameraConfig`.

    Attributes (torch float32 unless noted):
        fx, fy, cx, cy: intrinsics [px] (floats).
        position: camera centre in the car frame ``(3,)`` [m].
        axes: rows ``f, r, dn`` in the car frame ``(3, 3)``.
        rays: unit ray directions in the car frame ``(H, W, 3)``.
        horizon_row: first row whose rays point below the horizon (int).
    """

    def __init__(self, config: CameraConfig = CameraConfig()) -> None:
        self.config = c = config
        p = math.radians(c.pitch_deg)
        self.fx = self.fy = (c.width / 2) / math.tan(math.radians(c.hfov_deg) / 2)
        self.cx, self.cy = c.width / 2, c.height / 2
        self.position = torch.tensor([c.forward_offset, 0.0, c.mount_height], dtype=torch.float64)
        self.axes = torch.tensor([[math.cos(p), 0.0, -math.sin(p)],
                                  [0.0, -1.0, 0.0],
                                  [-math.sin(p), 0.0, -math.cos(p)]], dtype=torch.float64)
        xn = (torch.arange(c.width, dtype=torch.float64) + 0.5 - self.cx) / self.fx
        yn = (torch.arange(c.height, dtype=torch.float64) + 0.5 - self.cy) / self.fy
        f, r, dn = self.axes
        rays = f + xn[None, :, None] * r + yn[:, None, None] * dn
        self.rays64 = rays / rays.norm(dim=-1, keepdim=True)
        self.rays = self.rays64.float()
        # Ray elevation is a function of the row alone (no roll): dz = -sin p - yn cos p.
        dz_row = -math.sin(p) - yn * math.cos(p)
        below = (dz_row < -1e-9).nonzero()
        self.horizon_row = int(below[0]) if below.numel() else c.height

    @property
    def shape(self) -> tuple[int, int]:
        return self.config.height, self.config.width

    def project_car(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Project car-frame points ``(..., 3)`` [m] to continuous pixel coordinates.

        Returns ``(u, v, depth)``, each ``(...)``: column and row [px] (pixel ``(i, j)`` covers
        ``[j, j+1) x [i, i+1)``) and the depth along the optical axis [m]; points with
        ``depth <= 0`` are behind the camera and their ``u, v`` are meaningless.
        """
        q = points.to(torch.float64) - self.position
        f, r, dn = self.axes
        depth = q @ f
        safe = torch.where(depth.abs() < 1e-12, torch.full_like(depth, 1e-12), depth)
        return self.cx + self.fx * (q @ r) / safe, self.cy + self.fy * (q @ dn) / safe, depth

    def ground_points(self) -> dict[str, Tensor]:
        """Where the rays of the ground rows meet the ground ``z = 0``.

        Returns a dict of ``(Hg, W)`` float64 tensors for rows ``horizon_row..H-1``:
        ``x, y`` car-frame ground point [m] (rays beyond ``max_range`` are cut there),
        ``dist`` horizontal distance from the camera [m] (uncut, at most 1e4), and ``footprint``
        the lateral ground size of one pixel [m].
        """
        h = self.config.mount_height
        rays = self.rays64[self.horizon_row:]
        dz = rays[..., 2]
        t = h / (-dz)
        horiz = rays[..., :2].norm(dim=-1)
        dist = (t * horiz).clamp(max=1e4)
        t_cut = torch.minimum(t, self.config.max_range / horiz)
        x = self.position[0] + t_cut * rays[..., 0]
        y = self.position[1] + t_cut * rays[..., 1]
        # One pixel subtends ~1/fx rad across the ray; on the ground that is dist/fx wide.
        slant = (dist**2 + h**2).sqrt()
        footprint = slant / self.fx
        return {"x": x, "y": y, "dist": dist, "footprint": footprint}
