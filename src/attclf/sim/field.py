"""Road-coordinate field: ``(s, l)`` of every ground point near a road, on a world grid.

Per pixel the renderer needs the road coordinates of the ground point it sees: arc length
``s`` [m] of the closest centerline point and signed lateral offset ``l`` [m] (left positive,
the ``d`` of :mod:`attclf.dynamics`). Projecting every pixel onto the centerline per frame is
expensive and fragile in sharp curves, so it is done once per road on a world grid and read
back per frame with one bilinear ``grid_sample``. The closest-point field of a smooth curve is
smooth away from its medial axis, so bilinear reads are accurate to a few millimetres at
0.5 m cells for the road's curvatures (|kappa| <= 0.1 1/m).

The signed ``l`` jumps across the medial axis (where two road sections are equally far),
and a bilinear read there would invent a thin phantom road. A third channel ``|l|`` is
continuous everywhere; where it exceeds ``trust`` [m] the lateral offset is read as
``sign(l) * |l|`` instead.
"""

from __future__ import annotations

import math
import weakref

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from attclf.road import Road

_CACHE: weakref.WeakKeyDictionary[Road, dict] = weakref.WeakKeyDictionary()


class RoadField:
    """The ``(s, l, |l|)`` field of one road.

    Attributes:
        tex: ``(1, 3, ny, nx)`` float32 grid, channels ``s, l, |l|``.
        x0, y0: world coordinates of cell ``(0, 0)``'s centre [m].
        cell: cell size [m].
        nx, ny: grid size.
    """

    trust = 8.0

    def __init__(self, road: Road, cell: float = 0.5, margin: float = 60.0, s_pad: tuple[float, float] = (30.0, 60.0)):
        if not cell > 0:
            raise ValueError(f"field cell must be positive, got {cell!r}")
        self.cell = cell
        # Beyond the road's ends the centerline continues (Road.centerline extrapolates);
        # only a short piece of it is kept, since a long extension can cross the road itself.
        s = np.arange(-s_pad[0], road.length + s_pad[1], 0.5 * cell)
        st = torch.as_tensor(s, dtype=torch.float64)
        cx, cy, _ = (a.numpy() for a in road.centerline(st))
        self.x0, self.y0 = float(cx.min() - margin), float(cy.min() - margin)
        self.nx = int(math.ceil((cx.max() + margin - self.x0) / cell)) + 1
        self.ny = int(math.ceil((cy.max() + margin - self.y0) / cell)) + 1
        ix = np.rint((cx - self.x0) / cell).astype(np.int64)
        iy = np.rint((cy - self.y0) / cell).astype(np.int64)
        seed = np.full((self.ny, self.nx), -1, dtype=np.int64)
        seed[iy, ix] = np.arange(s.size)
        edt, (jy, jx) = ndimage.distance_transform_edt(seed < 0, return_indices=True)
        k = seed[jy, jx]
        gx = self.x0 + cell * np.arange(self.nx)
        gy = self.y0 + cell * np.arange(self.ny)
        ex = gx[None, :] - cx[k]
        ey = gy[:, None] - cy[k]
        phi = np.asarray(road.centerline(st)[2])[k]
        c, sn = np.cos(phi), np.sin(phi)
        s_out = s[k] + ex * c + ey * sn
        lat = -ex * sn + ey * c
        dist = np.hypot(ex, ey)
        # Near the road the seed is refined by Newton on (p - c(s)) . t(s) = 0; far away
        # (where nothing is drawn from it but verge) the seed's tangent line is enough.
        near = edt * cell < 25.0
        px = torch.as_tensor(np.broadcast_to(gx[None, :], k.shape)[near])
        py = torch.as_tensor(np.broadcast_to(gy[:, None], k.shape)[near])
        s_t = torch.as_tensor(s[k[near]])
        for _ in range(3):
            xc, yc, ph = road.centerline(s_t)
            ex_t, ey_t = px - xc, py - yc
            along = ex_t * torch.cos(ph) + ey_t * torch.sin(ph)
            lat_t = -ex_t * torch.sin(ph) + ey_t * torch.cos(ph)
            denom = (1 - road.kappa(s_t) * lat_t).clamp(min=0.2)
            # Capped: beyond a centre of curvature the iteration is ill-posed.
            s_t = s_t + (along / denom).clamp(-2 * cell, 2 * cell)
        xc, yc, ph = road.centerline(s_t)
        s_out[near] = s_t.numpy()
        lat[near] = (-(px - xc) * torch.sin(ph) + (py - yc) * torch.cos(ph)).numpy()
        dist[near] = torch.sqrt((px - xc) ** 2 + (py - yc) ** 2).numpy()
        s_t, lat, dist = (torch.as_tensor(a) for a in (s_out, lat, dist))
        # Channels last: a bilinear read gathers the three channels of a cell from one place
        # (the fields are far larger than the caches; per read, 2 cache lines instead of 6).
        self.tex = torch.stack([s_t, lat, dist]).float().unsqueeze(0).contiguous(memory_format=torch.channels_last)
        # Map world (X, Y) to grid_sample's [-1, 1] (align_corners=True: -1 = first centre).
        self.scale_x = 2.0 / (cell * (self.nx - 1))
        self.scale_y = 2.0 / (cell * (self.ny - 1))

    def lookup(self, X: Tensor, Y: Tensor) -> tuple[Tensor, Tensor]:
        """Road coordinates ``(s, l)`` [m] of world points ``X, Y`` of shape ``(n, P)``."""
        grid = torch.stack([(X - self.x0) * self.scale_x - 1, (Y - self.y0) * self.scale_y - 1], dim=-1)
        return self.sample(grid.float())

    def sample(self, grid: Tensor) -> tuple[Tensor, Tensor]:
        """Read the field at normalised coordinates ``grid (n, P, 2)``; returns ``s, l (n, P)``."""
        out = torch.nn.functional.grid_sample(self.tex, grid.unsqueeze(0), mode="bilinear",
                                              padding_mode="border", align_corners=True)[0]
        s, lat, absl = out[0], out[1], out[2]
        far = absl > self.trust
        lat = torch.where(far, torch.copysign(absl, lat), lat)
        return s, lat

    def sample_raw(self, grid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Raw channels ``s, l, |l|`` ``(n, P)`` at ``grid (n, P, 2)``, without the far-field fix."""
        out = self.sample_channels(grid)
        return out[0], out[1], out[2]

    def sample_channels(self, grid: Tensor) -> Tensor:
        """Raw channels ``(3, n, P)`` (``s, l, |l|``) at ``grid (n, P, 2)``."""
        return torch.nn.functional.grid_sample(self.tex, grid.unsqueeze(0), mode="bilinear",
                                               padding_mode="border", align_corners=True)[0]

    def world_to_grid(self) -> tuple[float, float, float, float]:
        """``(ax, bx, ay, by)`` with normalised coordinates ``ax*X + bx``, ``ay*Y + by``."""
        return self.scale_x, -self.x0 * self.scale_x - 1, self.scale_y, -self.y0 * self.scale_y - 1


def road_field(road: Road, cell: float = 0.5) -> RoadField:
    """The field of ``road``, built on first use and cached for the road's lifetime."""
    entry = _CACHE.get(road)
    if entry is None:
        entry = _CACHE[road] = {}
    if cell not in entry:
        entry[cell] = RoadField(road, cell)
    return entry[cell]
