"""Batched procedural renderer: a batch of poses in, a batch of uint8 frames out.

Per frame, with everything that depends only on the camera precomputed:

1. **Ground rows** (below the horizon, see :mod:`attclf.sim.camera`): each pixel's ground
   point is fixed in the car frame; one batched matmul moves it to the road field's grid
   coordinates for each pose, and one ``grid_sample`` per road reads ``(s, l)`` (see
   :mod:`attclf.sim.field`). Shading is a function of ``(s, l)``: verge, shoulder, asphalt,
   patches, edge and centre lines (box-filtered over the pixel footprint so far lines fade
   instead of flickering), texture, shadow bands, wet specular, snow sparkle, headlights, fog.
2. **Sky rows**: horizon-to-zenith gradient, clouds, distant hills at the world azimuth.
3. **Objects**: vertical quads (billboards for trees and poles, road-aligned facades for
   buildings and fence panels) projected per column; per column the two nearest quads are
   drawn, far first, each as up to two row intervals (crown and trunk, rails...), so near
   objects occlude far ones and the ground, and move with parallax.
4. **Camera**: sun glow and glare bloom, exposure, vignetting, blur, sensor noise.

All per-frame work is a few dozen tensor ops over the batch; nothing loops over pixels.
Speed (CPU, memory-bound): every full-image elementwise pass costs about the same, so the
code counts passes. Colour terms are small matmuls over single-channel maps (a 3-channel
broadcast pass costs three); terms that only some scenes have (shadows, wet road, snow
sparkle, glare, blur, single-lane edges) run on the frames that have them; hashes of
integer cells are table lookups; sensor noise is a window into a fixed noise bank.
Noise is a function of (pixel, frame, scene), so frames are reproducible without RNG state.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor

from attclf.road import Road
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.field import road_field
from attclf.sim.scene import CONIFER, FENCE, OBJ_DIM, PARAM_LAYOUT, PARAM_SLICES, TREE, Scene

# Roadside objects considered per pose (a window in s) and drawn per column.
_OBJ_WINDOW = 32
_OBJ_LAYERS = 2
_OBJ_BEHIND = 15.0  # [m] objects this far behind the car's s still enter the window
# Fixed texture frequencies (along s, across l) [rad/m]; scenes vary amplitude and phase.
_TEX = ((0.9, 1.7), (0.23, -0.61), (2.9, 0.4))
_PATCH_CELL = 6.0  # [m] patch cells along s
_PATCH_PAD = 16  # patch cells before s = 0 in the per-chunk table
_SHADOW_OFF = 4096  # shadow band index offset in the band table (bands -4096..4095)
_NOISE_SPAN = 1 << 16  # noise-bank window offsets per frame


def _frac(x: Tensor) -> Tensor:
    return x - torch.floor(x)


def _hash(x: Tensor) -> Tensor:
    """Cheap deterministic pseudo-random value in [0, 1) per element of ``x``."""
    return _frac(torch.sin(x) * 43758.5453)


# Shadow gaps: which band (integer cell of the band coordinate) is left out, as a table.
_SHADOW_GAP = ((_hash(torch.arange(-_SHADOW_OFF, _SHADOW_OFF, dtype=torch.float32) * 3.7) - 0.35) * 1e4).clamp(0, 1)


class _Params:
    """Scene parameters of a batch: ``p[name]`` is ``(B, 1)`` for scalars, ``(B, n)`` else."""

    def __init__(self, P: Tensor) -> None:
        self.P = P
        cols = P.T.unsqueeze(-1).unbind(0)  # one op for all (B, 1) column views
        self._v = {name: (cols[PARAM_SLICES[name].start] if n == 1 else P[:, PARAM_SLICES[name]])
                   for name, n in PARAM_LAYOUT}
        self.np = P.numpy()

    def __getitem__(self, name: str) -> Tensor:
        return self._v[name]

    def rows(self, name: str, pred=lambda x: x > 0) -> np.ndarray:
        """Batch indices where the scalar parameter ``name`` satisfies ``pred``."""
        return np.flatnonzero(pred(self.np[:, PARAM_SLICES[name].start]))


class Renderer:
    """Renders frames of one camera.

    Args:
        camera: camera geometry; image size ``(H, W)`` from it.
        field_cell: road-field cell [m] (see :class:`attclf.sim.field.RoadField`).
    """

    def __init__(self, camera: CameraConfig = CameraConfig(), field_cell: float = 0.5) -> None:
        self.camera = cam = Camera(camera)
        self.field_cell = field_cell
        H, W = cam.shape
        self.H, self.W, self.hr = H, W, cam.horizon_row
        self._init_ground(cam)
        self._init_sky(cam)
        self.rays = cam.rays.reshape(-1, 3)
        v = torch.arange(H, dtype=torch.float32) + 0.5
        self.row_v = v[:, None]
        self.col_u = torch.arange(W, dtype=torch.float32) + 0.5
        yy, xx = torch.meshgrid(v / H - 0.5, self.col_u / W - 0.5, indexing="ij")
        self.vig = (xx**2 + yy**2).reshape(-1) * 2.0
        # Sensor noise bank: uniform noise with unit variance (3.46 = sqrt(12)) in 8-bit units;
        # a frame reads H*W consecutive values from an offset hashed from (frame, scene).
        gen = torch.Generator().manual_seed(20230601)
        bank = (torch.rand(H * W + _NOISE_SPAN, generator=gen) - 0.5) * (3.46 * 255.0)
        self._noise = bank.as_strided((_NOISE_SPAN, H * W), (1, 1))
        self._half = torch.tensor(0.5)
        self._one = torch.tensor(1.0)
        self._zero = torch.tensor(0.0)

    def _init_ground(self, cam: Camera) -> None:
        """Per ground pixel ``(Pg,)`` float32 maps that depend on the camera only."""
        gp = cam.ground_points()
        self.g_xy1 = torch.stack([gp["x"], gp["y"], torch.ones_like(gp["x"])], dim=-1).reshape(-1, 3).float()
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

    def _init_sky(self, cam: Camera) -> None:
        """Per sky row / column maps; cloud rows as a basis (angle sums, see :meth:`_sky`)."""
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

    # -- public -----------------------------------------------------------------------------

    chunk = 16  # poses per inner pass: keeps the working set in cache
    threads: int | None = None  # chunk-parallel workers; None: torch.get_num_threads()

    def render(self, roads: list[Road], scenes: list[Scene], s: Tensor, d: Tensor, mu: Tensor,
               frame: Tensor | None = None) -> Tensor:
        """Render one frame per pose.

        Args:
            roads: ``B`` roads (the same object may repeat; its field is built once).
            scenes: ``B`` scenes.
            s, d, mu: poses ``(B,)`` [m, m, rad] in each road's curvilinear frame.
            frame: ``(B,)`` frame counters that seed the sensor noise (default 0).

        Returns:
            ``(B, H, W, 3)`` uint8 images.
        """
        B = len(roads)
        if len(scenes) != B:
            raise ValueError(f"render needs one scene per road, got {B} roads and {len(scenes)} scenes")
        s, d, mu = (torch.as_tensor(a, dtype=torch.float64).reshape(-1) for a in (s, d, mu))
        if not (s.shape[0] == d.shape[0] == mu.shape[0] == B):
            raise ValueError(f"render needs B={B} poses, got shapes {tuple(s.shape)}, {tuple(d.shape)}, {tuple(mu.shape)}")
        if not bool(torch.isfinite(torch.stack([s, d, mu])).all()):
            raise ValueError(f"render got non-finite poses: s={s.tolist()}, d={d.tolist()}, mu={mu.tolist()}")
        frame = torch.zeros(B) if frame is None else torch.as_tensor(frame, dtype=torch.float32).reshape(B)
        out = torch.empty(B, self.H, self.W, 3, dtype=torch.uint8)
        # Whole-batch work once (not per chunk): world poses per road, object windows.
        Xn, Yn, psin = (np.empty(B) for _ in range(3))
        groups = _group(roads)
        s_np, d_np, mu_np = s.numpy(), d.numpy(), mu.numpy()
        for road, idx in groups:
            i = idx.numpy()
            Xn[i], Yn[i], psin[i] = road.to_world_np(s_np[i], d_np[i], mu_np[i])  # NumPy: ~10x less overhead
        X, Y, psi = torch.from_numpy(Xn), torch.from_numpy(Yn), torch.from_numpy(psin)
        fo = self.camera.config.forward_offset
        pose = torch.stack([X, Y, psi, X + fo * torch.cos(psi), Y + fo * torch.sin(psi)], dim=1)
        P = torch.stack([sc.params for sc in scenes])
        obj, valid = _object_windows(scenes, s)
        # Poses sorted by road, so that each road's poses in a chunk are one slice.
        perm = torch.cat([idx for _, idx in groups])
        permuted = bool((perm != torch.arange(B)).any())
        if permuted:
            order = perm.tolist()
            roads, scenes = [roads[i] for i in order], [scenes[i] for i in order]
            pose, P, obj, valid, frame = pose[perm], P[perm], obj[perm], valid[perm], frame[perm]
        quads = self._quads(pose, obj, valid)

        def work(lo: int) -> None:
            hi = min(B, lo + self.chunk)
            self._render_chunk(roads[lo:hi], _Params(P[lo:hi]), pose[lo:hi], None if quads is None else quads[lo:hi],
                               frame[lo:hi], out[lo:hi])

        # Ops here are small (one chunk): torch's intra-op threading only adds barrier waits,
        # so each op runs single-threaded and the threads (torch.get_num_threads() unless
        # ``self.threads`` says otherwise) take whole chunks instead.
        workers = self.threads or torch.get_num_threads()
        starts = list(range(0, B, self.chunk))
        prev = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            if workers > 1 and len(starts) > 1:
                with ThreadPoolExecutor(max_workers=min(workers, len(starts))) as pool:
                    list(pool.map(work, starts))
            else:
                for lo in starts:
                    work(lo)
        finally:
            torch.set_num_threads(prev)
        if permuted:  # (index_select of flat rows: indexing a 4-D uint8 tensor is far slower)
            out = out.view(B, -1).index_select(0, torch.argsort(perm)).view(B, self.H, self.W, 3)
        return out

    def _render_chunk(self, roads, p: _Params, pose: Tensor, quads: Tensor | None, frame: Tensor,
                      dst: Tensor) -> None:
        """Render one chunk of poses into ``dst (B, H, W, 3)`` uint8."""
        B, H, W, hr = len(roads), self.H, self.W, self.hr
        psi = pose[:, 2].float()
        img = torch.empty(B, 3, H, W)
        el, az = p["sun_el"], p["sun_az"] - psi[:, None]
        sun = torch.cat([torch.cos(el) * torch.cos(az), torch.cos(el) * torch.sin(az), torch.sin(el)], dim=1)
        # Cosine of the angle between pixel ray and sun: the sky needs its rows, glare all.
        glare = p.rows("glare")
        n_cos = H * W if glare.size else hr * W
        cos_sun = sun @ self.rays[:n_cos].T  # (B, n_cos)
        if hr > 0:
            img[:, :, :hr] = self._sky(p, psi, cos_sun[:, : hr * W])
        if hr < H:
            img[:, :, hr:] = self._ground(p, roads, pose, az).view(B, 3, H - hr, W)
        self._objects(img, p, quads)
        self._camera_effects(img, p, cos_sun, glare, frame, dst)

    # -- stages (channels first: per-pixel masks broadcast over an outer colour axis) --------

    def _sky(self, p: _Params, psi: Tensor, cos_sun: Tensor) -> Tensor:
        """Sky rows ``(B, 3, hr, W)``; ``cos_sun (B, hr*W)``."""
        hr, W = self.hr, self.W
        t = self.sky_t[None, None, :, None]
        hor = p["sky_horizon"][:, :, None, None]
        sky = torch.lerp(hor, p["sky_zenith"][:, :, None, None], t)  # (B, 3, hr, 1)
        az_w = self.col_az[None, :] + psi[:, None]  # (B, W) world azimuth of each column
        ph = p["cloud_phase"]
        a3, a7 = 3 * az_w + ph[:, 0:1], 7 * az_w + ph[:, 1:2]
        cols = torch.stack([torch.sin(a3), torch.cos(a3), torch.sin(a7), torch.cos(a7)], dim=1)  # (B, 4, W)
        clouds = torch.matmul(self.cloud_rows, cols.mul_(p["cloud_amp"][:, :, None])).clamp_(min=0)  # (B, hr, W)
        out = sky + clouds[:, None]
        glow = np.flatnonzero((p.np[:, PARAM_SLICES["sun_disc"].start] > 0) & (cos_sun.amax(dim=1) > 0.95).numpy())
        if glow.size:
            g = torch.from_numpy(glow)
            rgb = (p["sun_disc"] * p["sun_rgb"])[g]
            out[g] += torch.bmm(rgb[:, :, None], _sun_glow(cos_sun[g])[:, None]).view(-1, 3, hr, W)
        # Hills: a silhouette at the horizon whose height is periodic in world azimuth.
        hp = p["hill_phase"]
        top = p["hill_el"] + p["hill_amp"] * (torch.sin(2 * az_w + hp[:, 0:1]) + 0.5 * torch.sin(5 * az_w + hp[:, 1:2])
                                              + 0.25 * torch.sin(13 * az_w + hp[:, 2:3]))
        hill = torch.sub(top[:, None, :], self.sky_elev[None, :, None]).mul_(400.0).clamp_(0, 1)[:, None]  # (B,1,hr,W)
        hill_rgb = (p["hill_rgb"] * (0.6 + 0.4 * p["sun_disc"]))[:, :, None, None]
        return out.lerp_(hill_rgb.expand_as(out), hill)

    def _sample_field(self, roads, pose: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``s, l, |l|`` ``(B, Pg)`` [m] of every ground pixel's ground point."""
        B, Pg = len(roads), self.g_xy1.shape[0]
        groups = _group(roads)
        fields = [road_field(road, self.field_cell) for road, _ in groups]
        # Per pose, car frame -> the field's normalised grid coordinates: (B, 3, 2) affine maps.
        coef = torch.empty(B, 4, dtype=torch.float64)
        for fld, (_, idx) in zip(fields, groups):
            coef[idx] = torch.tensor(fld.world_to_grid(), dtype=torch.float64)
        ax, bx, ay, by = coef.unbind(1)
        X, Y, psi = pose[:, 0], pose[:, 1], pose[:, 2]
        c, sn = torch.cos(psi), torch.sin(psi)
        A = torch.stack([ax * c, ay * sn, -ax * sn, ay * c, ax * X + bx, ay * Y + by], dim=1).view(B, 3, 2).float()
        grid = torch.matmul(self.g_xy1, A)  # (B, Pg, 2)
        if len(groups) == 1:
            return fields[0].sample_raw(grid)
        out = torch.empty(3, B, Pg)
        for fld, (_, idx) in zip(fields, groups):
            lo, hi = int(idx[0]), int(idx[-1]) + 1
            if hi - lo == idx.numel():  # contiguous (render() sorts poses by road)
                for ch, x in zip(out, fld.sample_raw(grid[lo:hi])):
                    ch[lo:hi] = x
            else:
                for ch, x in zip(out, fld.sample_raw(grid[idx])):
                    ch.index_copy_(0, idx, x)
        return out[0], out[1], out[2]

    def _ground(self, p: _Params, roads, pose: Tensor, sun_az: Tensor) -> Tensor:
        """Ground pixels ``(B, 3, Pg)``; ``sun_az (B, 1)`` sun azimuth in the car frame."""
        B = p.P.shape[0]
        s, lat, absl = self._sample_field(roads, pose)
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

        # Weights of the surface colours (verge, shoulder, asphalt, edge, centre, patch).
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
            dash.sub_(p["dash_duty"]).mul_(-30.0).clamp_(0, 1).add_((p["dash_duty"] >= 1).float())
            cen.mul_(dash).clamp_(max=1)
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
        names = ("verge_rgb", "shoulder_rgb", "asphalt_rgb", "edge_rgb", "center_rgb", "patch_rgb")[: w.shape[1]]
        albedo = torch.bmm(torch.stack([p[n] for n in names], dim=2), w)  # (B, 3, Pg)
        # Texture: a few sinusoids in (s, l), faded where a pixel spans a period.
        ph = p["tex_phase"]
        tex = None
        for k, (fs, fl) in enumerate(_TEX):
            arg = torch.add(ph[:, k:k + 1], s, alpha=fs).add_(lat, alpha=fl).sin_()
            tex = arg.mul_(self.g_tex_att[k]) if tex is None else tex.addcmul_(arg, self.g_tex_att[k])
        amp = torch.addcmul(p["tex_verge"], asp, p["tex_asphalt"] - p["tex_verge"])
        shade = tex.mul_(amp).mul_(nl).add_(1)
        # Fog: share of the surface left (keep), the rest is fog colour.
        keep = torch.mul(self.g_dist, -(p["fog_density"] + 0.002)).exp_()
        torch.minimum(keep, self.g_near, out=keep)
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
        col = albedo.mul_(torch.bmm(torch.stack(L, dim=2), torch.stack(F, dim=1)))
        # Emission: fog; wet asphalt mirrors the sky and the sun in a streak below it; snow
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
            spark = _hash(torch.mul(s[g], 17.31).add_(lat[g], alpha=41.7)).sub_(0.97).mul_(1e4).clamp_(0, 1)
            sp = torch.zeros_like(keep)
            sp[g] = spark.mul_(w[g, 0]).mul_(keep[g])
            E.append(p["sun_rgb"] * (p["snow"] * p["glare"]))
            G.append(sp)
        return col.baddbmm_(torch.stack(E, dim=2), torch.stack(G, dim=1))

    def _patches(self, p: _Params, roads, s: Tensor, lat: Tensor, asp: Tensor) -> Tensor:
        """Asphalt patches ``(B, Pg)`` in [0, 1]: per 6 m cell along s, present with the
        scene's probability, a 3 m wide strip at a hashed lateral offset."""
        n = int(math.ceil(max(r.length for r in roads) / _PATCH_CELL)) + 2 * _PATCH_PAD
        cell = torch.arange(n, dtype=torch.float32) - _PATCH_PAD
        # One table per scene: the strip's lateral centre [m] in cells with a patch, far
        # away (no strip) in the others.
        on = p["patch_prob"] > _hash(cell * 12.9898 + p["patch_seed"])  # (B, n)
        centre = torch.where(on, _hash(cell * 4.1414 + 7.0) * 6 - 2, 1e6)
        idx = torch.mul(s, 1 / _PATCH_CELL).add_(_PATCH_PAD).long().clamp_(0, n - 1)
        strip = torch.gather(centre, 1, idx).sub_(lat).abs_().sub_(1.5).mul_(self.g_neg_inv_fp).clamp_(0, 1)
        return strip.mul_(asp)

    def _shadow_bands(self, p: _Params, rows: np.ndarray, s: Tensor, lat: Tensor, sk: Tensor) -> Tensor:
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
        band.mul_(_SHADOW_GAP[cell.add_(_SHADOW_OFF).long().clamp_(0, 2 * _SHADOW_OFF - 1)])
        out = torch.zeros_like(sk)
        out[g] = band.mul_(sk[g])
        return out

    def _quads(self, pose: Tensor, obj: Tensor, valid: Tensor) -> Tensor | None:
        """Project the object windows ``obj (B, J, OBJ_DIM)`` once for the whole batch (many
        small ops: per chunk they would cost more than the pixels). Returns ``(B, J, Q)``
        records (see ``_Q``) or None when no pose sees an object."""
        if not bool(valid.any()):
            return None
        cam = self.camera
        cp, sp = math.cos(math.radians(cam.config.pitch_deg)), math.sin(math.radians(cam.config.pitch_deg))
        hcam = cam.config.mount_height
        psi = pose[:, 2].float()[:, None]
        c, sn = torch.cos(psi), torch.sin(psi)
        rx, ry = obj[..., 1] - pose[:, 3].float()[:, None], obj[..., 2] - pose[:, 4].float()[:, None]
        fw, lf = rx * c + ry * sn, -rx * sn + ry * c  # car-frame offsets from the camera (B, J)
        hw, height = obj[..., 5], obj[..., 6]
        dfx, dfy = obj[..., 3] * c + obj[..., 4] * sn, -obj[..., 3] * sn + obj[..., 4] * c
        billboard = (obj[..., 3] == 0) & (obj[..., 4] == 0)
        rng = torch.sqrt(fw**2 + lf**2).clamp(min=1e-3)
        # Billboards turn their width across the line of sight; facades stay along the road.
        ex = torch.where(billboard, -lf / rng, dfx) * hw
        ey = torch.where(billboard, fw / rng, dfy) * hw
        near = 0.3
        zoff = (0.5 * height - hcam) * sp

        def zmid(f_):  # depth of the quad's mid height [m]
            return f_ * cp - zoff

        f1, l1, f2, l2 = fw - ex, lf - ey, fw + ex, lf + ey
        z1, z2 = zmid(f1), zmid(f2)
        # Clip facades at the near plane so a fence beside the car still draws.
        t1 = ((near - z1) / (z2 - z1)).clamp(0, 1).nan_to_num(0.0) * (z1 < near)
        t2 = ((near - z2) / (z1 - z2)).clamp(0, 1).nan_to_num(0.0) * (z2 < near)
        f1, l1, f2, l2 = f1 + t1 * (f2 - f1), l1 + t1 * (l2 - l1), f2 + t2 * (f1 - f2), l2 + t2 * (l1 - l2)
        z1, z2 = zmid(f1), zmid(f2)
        ok_obj = (valid > 0) & (z1 >= near * 0.99) & (z2 >= near * 0.99) & (torch.minimum(z1, z2) < cam.config.max_range)

        def proj(f_, l_, z_):
            u = cam.cx - cam.fx * l_ / z_
            v_top = cam.cy + cam.fy * (-f_ * sp - (height - hcam) * cp) / (f_ * cp - (height - hcam) * sp).clamp(min=0.05)
            v_bot = cam.cy + cam.fy * (-f_ * sp + hcam * cp) / (f_ * cp + hcam * sp).clamp(min=0.05)
            return u, 1.0 / z_, v_top, v_bot

        u1, iz1, ta, ba = proj(f1, l1, z1)
        u2, iz2, tb, bb = proj(f2, l2, z2)
        du = u2 - u1
        inv_du = 1.0 / torch.where(du.abs() < 1e-6, torch.ones_like(du), du)
        inf = torch.tensor(float("inf"))
        lo = torch.where(ok_obj, torch.minimum(u1, u2) - 0.5, inf)  # uncovered: empty column range
        hi = torch.maximum(u1, u2) + 0.5
        return torch.cat([torch.stack([lo, hi, u1, inv_du, iz1, iz2 - iz1, iz2, ta, tb - ta, ba, bb - ba, obj[..., 7], lf],
                                      dim=-1), obj[..., 8:14]], dim=-1)

    def _objects(self, img: Tensor, p: _Params, quads: Tensor | None) -> None:
        """Draw the two nearest roadside objects per column into ``img (B, 3, H, W)``;
        ``quads (B, J, Q)`` from :meth:`_quads`."""
        if quads is None:
            return
        B, J, Q = quads.shape
        W = self.W
        lo, hi, u1, inv_du, iz1, diz = (quads[..., k, None] for k in range(6))  # (B, J, 1)
        # Per column (B, J, W): which quads cover it and their inverse depth there.
        u = self.col_u
        a = torch.sub(u, u1).mul_(inv_du).clamp_(0, 1)
        key = torch.where((u > lo) & (u < hi), torch.addcmul(iz1, a, diz, out=a), -1.0)  # uncovered: -1
        # The two nearest covering quads per column (topk is slow on CPU; two max passes).
        k0v, k0 = key.max(dim=1)
        key.scatter_(1, k0[:, None], -2.0)
        k1v, k1 = key.max(dim=1)
        kidx = torch.stack([k0, k1], dim=1)  # nearest first, (B, K, W)
        kval = torch.stack([k0v, k1v], dim=1)
        # All records of the chosen quads in one gather, field-major so that each field is
        # a contiguous (B, K, W) tensor.
        rows = (kidx + (torch.arange(B) * J)[:, None, None]).view(-1)
        G = quads.reshape(B * J, Q).T.contiguous().index_select(1, rows).view(Q, B, 2, W)
        f = lambda k: G[k]  # noqa: E731
        a_k = torch.sub(u, f(2)).mul_(f(3)).clamp_(0, 1)
        iz_k = torch.addcmul(f(4), a_k, f(5))
        tc = a_k * f(6) / iz_k.clamp(min=1e-9)
        top = torch.addcmul(f(7), a_k, f(8))
        bot = torch.addcmul(f(9), a_k, f(10))
        typ, lateral = f(11), f(12)
        x = (tc - 0.5) * 2
        # Silhouettes as up to two row intervals in vv in [0 (top), 1 (bottom)] (small tensors).
        crown = 0.38 * (1 - x**2).clamp(min=0).sqrt()
        one, zero = torch.ones_like(x), torch.zeros_like(x)
        is_t, is_c, is_f = typ == TREE, typ == CONIFER, typ == FENCE
        post = _frac(tc * 2.0 + 0.05) < 0.1
        rail = is_f & ~post
        lo1 = torch.where(is_t, 0.42 - crown, torch.where(is_c, x.abs() * 0.85, torch.where(rail, 0.05 * one, zero)))
        hi1 = torch.where(is_t, 0.42 + crown, torch.where(is_c, 0.85 * one, torch.where(rail, 0.2 * one, one)))
        trunk = (is_t & (x.abs() < 0.16)) | (is_c & (x.abs() < 0.12))
        lo2 = torch.where(trunk, torch.where(is_t, 0.6 * one, 0.8 * one), torch.where(rail, 0.5 * one, one))
        hi2 = torch.where(rail, 0.62 * one, one)
        span = bot - top
        # Colour per layer and column: albedo, light, headlights on near objects, fog by depth.
        main = G[13:16].transpose(0, 1)  # (B, 3, K, W)
        trunk_c = G[16:19].transpose(0, 1)
        depth = 1.0 / iz_k.clamp(min=1e-4)
        in_beam = (1 - (lateral / (0.45 * depth + 1.0)) ** 2).clamp(min=0)
        sun_up = torch.sin(p["sun_el"]).clamp(min=0) * 0.8 + 0.1 * (p["sun_el"] > 0).float()
        light = (p["amb_rgb"] + sun_up * p["sun_rgb"])[:, :, None, None]
        light = light + (p["headlights"][:, :, None] * 1.2 * torch.exp(-depth / 15.0) * in_beam)[:, None]
        fog = (1 - torch.exp(-(p["fog_density"][:, :, None] + 0.002) * depth))[:, None]
        fog_rgb = p["fog_rgb"][:, :, None, None]
        col1 = torch.lerp(main * light, fog_rgb.expand_as(light), fog)  # (B, 3, K, W)
        col2 = torch.lerp(trunk_c * light, fog_rgb.expand_as(light), fog)
        # Row intervals [a, b] (x4 = edge sharpness [1/px]); layers not drawn get empty ones.
        inf = torch.tensor(float("inf"))
        drawn = kval > 0
        r1a = torch.where(drawn, top + lo1 * span, inf) * 4.0
        r2a = torch.where(drawn, top + lo2 * span, inf) * 4.0
        r1b = torch.maximum((top + hi1 * span) * 4.0, r1a)
        r2b = torch.maximum((top + hi2 * span) * 4.0, r2a)
        vK = self.row_v[None] * 4.0  # (1, H, 1)
        for k in (1, 0):  # far layer first
            # Only the rows some interval of this layer reaches (masks are zero elsewhere).
            ends = torch.stack([torch.minimum(r1a[:, k], r2a[:, k]).amin(), torch.maximum(
                torch.where(drawn[:, k], r1b[:, k], -inf), torch.where(drawn[:, k], r2b[:, k], -inf)).amax()]).tolist()
            if not math.isfinite(ends[0]):
                continue
            lo, hi = max(0, int(ends[0] / 4.0 - 1)), min(self.H, int(ends[1] / 4.0 + 2))
            if lo >= hi:
                continue
            v = vK[:, lo:hi]
            m1 = _box(v, r1a[:, k, None], r1b[:, k, None])  # (B, hi - lo, W)
            m2 = _box(v, r2a[:, k, None], r2b[:, k, None])
            c1, c2 = col1[:, :, k, None], col2[:, :, k, None]  # (B, 3, 1, W)
            colour = torch.addcmul(c2, m1[:, None], c1 - c2)
            img[:, :, lo:hi].lerp_(colour, m1.add_(m2).clamp_(max=1)[:, None])

    def _camera_effects(self, img: Tensor, p: _Params, cos_sun: Tensor, glare: np.ndarray, frame: Tensor,
                        dst: Tensor) -> None:
        """Glare, blur, exposure, vignetting, display curve and noise on ``img (B, 3, H, W)``,
        written to ``dst (B, H, W, 3)`` uint8."""
        B, _, H, W = img.shape
        flat = img.view(B, 3, H * W)
        if glare.size:
            # Glare: bloom and a veil around the sun that also covers the ground and objects.
            g = torch.from_numpy(glare)
            c = cos_sun[g]
            x = (c - 0.9).clamp_(min=0) * 10
            veil = (c - 0.2).clamp_(min=0) * 1.25
            bloom = x.mul_(x).mul_(1.5).addcmul_(veil, veil, value=0.35)
            flat[g] += torch.bmm((p["glare"] * p["sun_rgb"])[g][:, :, None], bloom[:, None])
        blur = p.rows("blur")
        if blur.size:
            # A 3x3 box blur (separable; border rows and columns blur along the border only),
            # mixed in by the scene's blur amount. Slices and in-place sums: far cheaper on
            # CPU than avg_pool2d or a depthwise conv2d at these sizes.
            g = torch.from_numpy(blur)
            x = img[g]
            soft = x.clone()
            soft[:, :, 1:-1].add_(x[:, :, :-2]).add_(x[:, :, 2:]).mul_(1 / 3)
            soft2 = soft.clone()
            soft2[..., 1:-1].add_(soft[..., :-2]).add_(soft[..., 2:]).mul_(1 / 3)
            img[g] = x.lerp_(soft2, p["blur"][g][:, :, None, None])
        # Exposure and vignetting (gain g > 0), then the display transfer: a sqrt curve (about
        # gamma 1/2) keeps dark scenes legible; sensor noise is added after it so its visible
        # strength does not depend on brightness. sqrt(clamp(g x, 0, 1)) is computed as
        # sqrt(g) sqrt(clamp(x, 0, 1/g)), the sqrt(g) folded into the last pass.
        gain = torch.mul(self.vig, -p["vignette"]).add_(1).mul_(p["exposure"])  # (B, H*W)
        flat.clamp_(min=self._zero, max=gain.reciprocal()[:, None]).sqrt_()
        # clamp(x + n, 0, 1) * 255 + 0.5, as one pass: 255 x + (255 n + 0.5) clamped.
        noise = torch.addcmul(self._half, self._noise[_noise_offsets(frame, p["noise_seed"][:, 0])], p["noise_std"])
        y = torch.addcmul(noise[:, None], flat, gain.sqrt_().mul_(255.0)[:, None]).clamp_(0.5, 255.5)
        # To uint8 (truncation), channels-last: one strided write per channel is the cheapest
        # transpose torch has on CPU here (permute + copy costs about twice as much).
        for c in range(3):
            dst[..., c] = y[:, c].view(B, H, W)


def _box(v: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Coverage of the rows ``v (1, H, 1)`` by intervals ``[a, b]`` ``(B, 1, W)``, ``b >= a``,
    each edge ramped over one unit: ``clamp(v - a) - clamp(v - b)`` -> ``(B, H, W)``."""
    m = torch.sub(v, a).clamp_(0, 1)
    return m.sub_(torch.sub(v, b).clamp_(0, 1))


def _noise_offsets(frame: Tensor, seed: Tensor) -> Tensor:
    """Noise-bank window per frame ``(B,)`` int64: an integer hash of (frame, scene seed)."""
    k = frame.long() * 1_000_003 + seed.long() * 7_919 + 12_345
    k = (k ^ (k >> 7)) * 2_654_435_761
    return (k ^ (k >> 13)) % _NOISE_SPAN


def _sun_glow(cos_sun: Tensor) -> Tensor:
    """Sky brightening around the sun: a wide halo and a small disc (polynomial, no exp:
    exp of large negative arguments hits slow denormals on CPU)."""
    halo = (cos_sun - 0.95).clamp(min=0) * 20
    disc = (cos_sun - 0.9995).clamp(min=0) * 2000
    return 0.6 * halo * halo + 3.0 * disc.clamp(max=1)


def _object_windows(scenes: list[Scene], s: Tensor) -> tuple[Tensor, Tensor]:
    """Per pose, the scene's objects from ``_OBJ_BEHIND`` m behind ``s`` on: ``(B, J, OBJ_DIM)``
    records and ``(B, J)`` validity (NumPy per pose: far cheaper than small torch ops)."""
    B, J = len(scenes), _OBJ_WINDOW
    obj = np.zeros((B, J, OBJ_DIM), dtype=np.float32)
    valid = np.zeros((B, J), dtype=np.float32)
    s_np = s.numpy()
    for b, sc in enumerate(scenes):
        arr = sc.objects_np
        if arr.shape[0] == 0:
            continue
        start = int(np.searchsorted(arr[:, 0], np.float32(s_np[b] - _OBJ_BEHIND)))
        take = arr[start:start + J]
        obj[b, : take.shape[0]] = take
        valid[b, : take.shape[0]] = 1.0
    return torch.from_numpy(obj), torch.from_numpy(valid)


def _group(roads: list[Road]) -> list[tuple[Road, Tensor]]:
    """Batch indices per distinct road object, in first-seen order."""
    seen: dict[int, tuple[Road, list[int]]] = {}
    for i, r in enumerate(roads):
        seen.setdefault(id(r), (r, []))[1].append(i)
    return [(r, torch.tensor(ix)) for r, ix in seen.values()]
