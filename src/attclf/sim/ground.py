"""Ground rows: road, verge, markings, texture, shadows, wet specular, snow sparkle, headlights, fog.

Each ground pixel's ground point is fixed in the car frame (see :mod:`attclf.sim.camera`); one
batched matmul moves it to the road field's grid coordinates for each pose, and one
``grid_sample`` per road reads ``(s, l)`` (see :mod:`attclf.sim.field`). Shading is a function of
``(s, l)``: verge, shoulder, asphalt, patches, edge and centre lines (box-filtered over the pixel
footprint so that far lines fade instead of flickering), texture, shadow bands, wet specular,
snow sparkle, headlights and fog. Colour terms are small matmuls of per-scene colours with
single-channel maps; terms only some scenes have run on the frames that have them.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from attclf.sim.batch import Params, group_roads, hash01, road_runs
from attclf.sim.camera import Camera
from attclf.sim.field import road_field
from attclf.sim.scene import PARAM_SLICES

# Fixed texture frequencies (along s, across l) [rad/m]; scenes vary amplitude and phase.
_TEX = ((0.9, 1.7), (0.23, -0.61), (2.9, 0.4))
_PATCH_CELL = 6.0  # [m] patch cells along s
_PATCH_PAD = 16  # patch cells before s = 0 in the per-chunk table
_SHADOW_OFF = 4096  # shadow band index offset in the band table (bands -4096..4095)


@lru_cache(maxsize=1)
def shadow_gaps() -> Tensor:
    """Which shadow band (integer cell of the band coordinate) is left out, ``(8192,)`` in
    [0, 1]. Built on first use, not at import: importing the package runs no torch work, so a
    forked worker never inherits a started thread pool."""
    return ((hash01(torch.arange(-_SHADOW_OFF, _SHADOW_OFF, dtype=torch.float32) * 3.7) - 0.35) * 1e4).clamp(0, 1)


class Ground:
    """The ground stage of one camera.

    Args:
        cam: the camera; per ground pixel ``(Pg,)`` float32 maps that depend on it only are
            precomputed.
        field_cell: road-field cell [m] (see :class:`attclf.sim.field.RoadField`).
    """

    def __init__(self, cam: Camera, field_cell: float) -> None:
        self.field_cell = field_cell
        self._one = torch.tensor(1.0)
        gp = cam.ground_points()
        self.g_xy1 = torch.stack([gp["x"], gp["y"], torch.ones_like(gp["x"])], dim=-1).reshape(-1, 3).float()
        self.g_x, self.g_y = self.g_xy1[:, 0].contiguous(), self.g_xy1[:, 1].contiguous()
        dist = gp["dist"].reshape(-1)
        self.g_dist = dist.float()
        fp = gp["footprint"].reshape(-1).clamp(min=1e-3)
        self.g_inv_fp = (1.0 / fp).float()
        self.g_neg_inv_fp = -self.g_inv_fp
        # Texture amplitude fades once a pixel covers more than a texture period (anti-alias).
        self.g_tex_att = torch.stack([(1 - fp * max(abs(a), abs(b)) / 3.0).clamp(0, 1) for a, b in _TEX]).float()
        # Far rows (beyond max_range, cut there) fade into the horizon haze: at most this
        # share of the surface is left there, whatever the fog.
        rmax = cam.config.max_range
        self.g_near = (1 - ((dist - 0.6 * rmax) / (0.4 * rmax)).clamp(0, 1)).float()
        gx, gy = gp["x"].reshape(-1), gp["y"].reshape(-1)
        # Low-beam pattern on the ground: bright 5-40 m ahead, +-25 deg, falling off with range.
        ang = torch.atan2(gy, gx)
        beam = torch.exp(-(ang / 0.45) ** 2) * (gx / 6.0).clamp(0, 1) * torch.exp(-((gx - 6.0).clamp(min=0) / 25.0))
        self.g_beam = (1.6 * beam).float()
        self._beam_rgb = torch.tensor([1.0, 0.97, 0.9])
        self.g_spec_range = (dist / 40.0).clamp(0, 1).float()
        self.g_az = ang.float()

    def __call__(self, p: Params, roads, pose: Tensor, sun_az: Tensor, out: Tensor | None = None) -> Tensor:
        """Ground pixels ``(B, 3, Pg)``, written to ``out`` when given (the frame's ground rows
        as ``(B, 3, Pg)``: no copy); ``sun_az (B, 1)`` sun azimuth in the car frame."""
        s, lat, absl = self._sample_field(roads, pose)
        w, asp, nl = self._surface_weights(p, roads, s, lat, absl)
        names = ("verge_rgb", "shoulder_rgb", "asphalt_rgb", "edge_rgb", "center_rgb", "patch_rgb")[: w.shape[1]]
        albedo = torch.bmm(torch.stack([p[n] for n in names], dim=2), w)  # (B, 3, Pg)
        shade = self._texture(p, s, lat, asp, nl)
        # Fog: share of the surface left (keep), the rest is fog colour.
        keep = torch.mul(self.g_dist, -(p["fog_density"] + 0.002)).exp_()
        torch.minimum(keep, self.g_near, out=keep)
        col = torch.mul(albedo, self._light(p, s, lat, shade, keep), out=albedo if out is None else out)
        E, G = self._emission(p, s, lat, w, asp, keep, sun_az)
        return col.baddbmm_(torch.stack(E, dim=2), torch.stack(G, dim=1))

    def _surface_weights(self, p: Params, roads, s: Tensor, lat: Tensor, absl: Tensor
                         ) -> tuple[Tensor, Tensor, Tensor]:
        """Weights ``w (B, 5 | 6, Pg)`` of the surface colours (verge, shoulder, asphalt, edge,
        centre and, where a scene has them, patches), the asphalt coverage ``asp (B, Pg)`` and
        ``1 - lines`` ``(B, Pg)``."""
        B = p.P.shape[0]
        inv_fp, neg_inv_fp = self.g_inv_fp, self.g_neg_inv_fp

        def dist_to(c: Tensor) -> Tensor:
            # |l - c|, made safe against the signed-l jump at medial axes: |l - c| >= |l| - |c|
            # holds exactly wherever the field is smooth, and far points keep their true |l|.
            return torch.maximum(torch.sub(lat, c).abs_(), absl - c.abs())

        def line(dist: Tensor, hw: Tensor, alpha: Tensor, out: Tensor) -> None:
            # Box filter of a line of half-width hw over the pixel footprint: covered fraction.
            fade = torch.mul(inv_fp, 2 * hw).clamp_(max=1).mul_(alpha)
            dist.sub_(hw).mul_(neg_inv_fp).add_(0.5).clamp_(0, 1)
            torch.mul(dist, fade, out=out)

        patches = p.rows("patch_prob")
        w = torch.empty(B, 6 if patches.size else 5, s.shape[1])
        # The centre line sits at l = w/2, and so does the edge of a two-lane road: one
        # distance serves both; single-lane roads (edge at l = 0) get theirs on their rows.
        d_half = dist_to(p["center_c"])
        a_e = d_half.clone()
        single = p.rows("edge_c", lambda x: x == 0)
        if single.size:
            g = torch.from_numpy(single)
            a_e[g] = torch.maximum(lat[g].abs(), absl[g])
        line(torch.sub(a_e, p["edge_e"]).abs_(), p["edge_hw"], p["edge_alpha"], w[:, 3])
        cen = w[:, 4]
        line(d_half.sub_(p["center_dd"]).abs_(), p["center_hw"], p["center_alpha"], cen)
        if (p.np[:, PARAM_SLICES["dash_duty"].start] < 1).any():
            dash = torch.addcdiv(p["dash_phase"], s, p["dash_period"]).remainder_(1.0)
            # Solid lines (duty >= 1) in the same batch keep dash = 1, so a frame does not
            # depend on the other frames of its batch.
            dash.sub_(p["dash_duty"]).mul_(-30.0).clamp_(0, 1)
            torch.maximum(dash, (p["dash_duty"] >= 1).float(), out=dash)
            cen.mul_(dash)
        road_e = p["edge_e"] + 0.25
        asp = torch.sub(a_e, road_e).mul_(neg_inv_fp).add_(0.5).clamp_(0, 1)
        sh = a_e.sub_(road_e + p["shoulder_w"]).mul_(neg_inv_fp).add_(0.5).clamp_(0, 1)
        nl = torch.add(w[:, 3], cen).neg_().add_(1)  # 1 - lines
        torch.add(self._one, sh, alpha=-1, out=w[:, 0])
        torch.sub(sh, asp, out=w[:, 1])
        if patches.size:
            patch = self._patches(p, roads, s, lat, asp)
            torch.sub(asp, patch, out=w[:, 2]).mul_(nl)
            torch.mul(patch, nl, out=w[:, 5])
        else:
            torch.mul(asp, nl, out=w[:, 2])
        return w, asp, nl

    def _texture(self, p: Params, s: Tensor, lat: Tensor, asp: Tensor, nl: Tensor) -> Tensor:
        """Shade ``(B, Pg)`` of the surface texture: a few sinusoids in (s, l), faded where a
        pixel spans a period, stronger on the verge than on asphalt, none on the lines."""
        ph = p["tex_phase"]
        (fs, fl), *rest = _TEX
        tex = torch.add(ph[:, 0:1], s, alpha=fs).add_(lat, alpha=fl).sin_().mul_(self.g_tex_att[0])
        for k, (fs, fl) in enumerate(rest, start=1):
            arg = torch.add(ph[:, k:k + 1], s, alpha=fs).add_(lat, alpha=fl).sin_()
            tex.addcmul_(arg, self.g_tex_att[k])
        amp = torch.addcmul(p["tex_verge"], asp, p["tex_asphalt"] - p["tex_verge"])
        return tex.mul_(amp).mul_(nl).add_(1)

    def _light(self, p: Params, s: Tensor, lat: Tensor, shade: Tensor, keep: Tensor) -> Tensor:
        """Light ``(B, 3, Pg)`` on the surface, shade and fog included."""
        # Light = ambient + sun * direct + headlights, times shade and fog, as one matmul of
        # per-scene colours with single-channel maps; shadows and headlights where present.
        sun_up = torch.sin(p["sun_el"]).clamp(min=0) + 0.15 * (p["sun_el"] > 0).float()
        sun = p["sun_rgb"] * sun_up
        shadows, lights = p.rows("shadow_strength"), p.rows("headlights")
        L = [p["amb_rgb"] + sun]
        F = [torch.mul(shade, keep)]
        if shadows.size:
            L.append(-sun * p["shadow_strength"])
            F.append(self._shadow_bands(p, shadows, s, lat, F[0]))
        if lights.size:
            L.append(self._beam_rgb * p["headlights"])
            F.append(torch.mul(F[0], self.g_beam))
        return torch.bmm(torch.stack(L, dim=2), torch.stack(F, dim=1))

    def _emission(self, p: Params, s: Tensor, lat: Tensor, w: Tensor, asp: Tensor, keep: Tensor,
                  sun_az: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """Emitted light as per-scene colours ``E`` ``(B, 3)`` and their maps ``G`` ``(B, Pg)``."""
        # Fog; wet asphalt mirrors the sky and the sun in a streak below it; snow
        # sparkles in glare.
        E, G = [p["fog_rgb"]], [torch.add(self._one, keep, alpha=-1)]
        wet = p.rows("wet")
        if wet.size:
            g = torch.from_numpy(wet)
            dz = torch.sub(self.g_az, sun_az[g]).mul_(1 / 0.12)
            streak = dz.mul_(dz).neg_().add_(1).clamp_(min=0)
            spec = torch.zeros_like(keep)
            spec[g] = streak.mul_(1.5 * p["sun_disc"][g]).add_(0.25).mul_(asp[g]).mul_(keep[g]).mul_(self.g_spec_range)
            E.append(p["sky_horizon"] * p["wet"])
            G.append(spec)
        sparkly = np.intersect1d(p.rows("snow"), p.rows("glare"))
        if sparkly.size:
            g = torch.from_numpy(sparkly)
            spark = hash01(torch.mul(s[g], 17.31).add_(lat[g], alpha=41.7)).sub_(0.97).mul_(1e4).clamp_(0, 1)
            sp = torch.zeros_like(keep)
            sp[g] = spark.mul_(w[g, 0]).mul_(keep[g])
            E.append(p["sun_rgb"] * (p["snow"] * p["glare"]))
            G.append(sp)
        return E, G

    def _sample_field(self, roads, pose: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``s, l, |l|`` ``(B, Pg)`` [m] of every ground pixel's ground point."""
        B = len(roads)
        runs = road_runs(roads)
        groups = [(road, torch.arange(lo, hi)) for road, lo, hi in runs] if runs is not None else group_roads(roads)
        fields = [road_field(road, self.field_cell) for road, _ in groups]
        # Per pose, car frame -> the field's normalised grid coordinates: a (3, 2) affine map.
        coef = np.empty((B, 4))
        for fld, (_, idx) in zip(fields, groups):
            coef[idx.numpy()] = fld.world_to_grid()
        ax, bx, ay, by = torch.from_numpy(coef).unbind(1)
        X, Y, psi = pose[:, 0], pose[:, 1], pose[:, 2]
        c, sn = torch.cos(psi), torch.sin(psi)
        A = torch.stack([ax * c, ay * sn, -ax * sn, ay * c, ax * X + bx, ay * Y + by], dim=1).view(B, 3, 2).float()
        # grid = [x y 1] @ A per pixel, as the two planes (B, Pg) of its columns: a K = 3 matmul
        # is several times slower on CPU than these passes and rounds the same way (products
        # rounded, then summed in order, no fused multiply-add).
        planes = torch.empty(B, 2, self.g_xy1.shape[0])
        for k in range(2):
            torch.mul(self.g_x, A[:, 0, k, None], out=planes[:, k]).add_(torch.mul(self.g_y, A[:, 1, k, None]))
            planes[:, k].add_(A[:, 2, k, None])
        grid = planes.transpose(1, 2)  # (B, Pg, 2), a view
        if len(fields) == 1:
            out = fields[0].sample_channels(grid)
        elif runs is not None:  # each road's poses one slice: one concatenation of the reads
            out = torch.cat([fld.sample_channels(grid[lo:hi]) for fld, (_, lo, hi) in zip(fields, runs)], dim=1)
        else:
            out = torch.empty(3, B, grid.shape[1])
            for fld, (_, idx) in zip(fields, groups):
                out.index_copy_(1, idx, fld.sample_channels(grid[idx]))
        return out[0], out[1], out[2]

    def _patches(self, p: Params, roads, s: Tensor, lat: Tensor, asp: Tensor) -> Tensor:
        """Asphalt patches ``(B, Pg)`` in [0, 1]: per 6 m cell along s, present with the
        scene's probability, a 3 m wide strip at a hashed lateral offset."""
        n = int(math.ceil(max(r.length for r in roads) / _PATCH_CELL)) + 2 * _PATCH_PAD
        cell = torch.arange(n, dtype=torch.float32) - _PATCH_PAD
        # One table per scene: the strip's lateral centre [m] in cells with a patch, far
        # away (no strip) in the others.
        on = p["patch_prob"] > hash01(cell * 12.9898 + p["patch_seed"])  # (B, n)
        centre = torch.where(on, hash01(cell * 4.1414 + 7.0) * 6 - 2, 1e6)
        idx = torch.mul(s, 1 / _PATCH_CELL).add_(_PATCH_PAD).long().clamp_(0, n - 1)
        strip = torch.gather(centre, 1, idx).sub_(lat).abs_().sub_(1.5).mul_(self.g_neg_inv_fp).clamp_(0, 1)
        return strip.mul_(asp)

    def _shadow_bands(self, p: Params, rows: np.ndarray, s: Tensor, lat: Tensor, sk: Tensor) -> Tensor:
        """Shadow bands across the road (trees, poles beside it), blobby edges, random gaps,
        times ``sk``; ``(B, Pg)``, zero outside ``rows``."""
        g = torch.from_numpy(rows)
        pick = lambda name: p[name][g]  # noqa: E731
        sg, lg = s[g], lat[g]
        q = torch.addcmul(sg, lg, pick("shadow_shear"))
        q = torch.addcdiv(pick("shadow_phase"), q, pick("shadow_period"))
        q.add_(torch.mul(lg, 1.3).add_(sg, alpha=0.5).sin_(), alpha=0.06)
        cell = torch.floor(q)
        band = q.sub_(cell).sub_(0.5).abs_().mul_(-16.0).add_(8 * pick("shadow_duty")).clamp_(0, 1)
        band.mul_(shadow_gaps()[cell.add_(_SHADOW_OFF).long().clamp_(0, 2 * _SHADOW_OFF - 1)])
        out = torch.zeros_like(sk)
        out[g] = band.mul_(sk[g])
        return out
