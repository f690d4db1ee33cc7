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
Noise is a hash of (pixel, frame, scene), so frames are reproducible without RNG state.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from attclf.road import Road
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.field import road_field
from attclf.sim.scene import CONIFER, FENCE, OBJ_DIM, PARAM_SLICES, TREE, Scene

# Roadside objects considered per pose (a window in s) and drawn per column.
_OBJ_WINDOW = 32
_OBJ_LAYERS = 2
_OBJ_BEHIND = 15.0  # [m] objects this far behind the car's s still enter the window
# Fixed texture frequencies (along s, across l) [rad/m]; scenes vary amplitude and phase.
_TEX = ((0.9, 1.7), (0.23, -0.61), (2.9, 0.4))


def _frac(x: Tensor) -> Tensor:
    return x - torch.floor(x)


def _hash(x: Tensor) -> Tensor:
    """Cheap deterministic pseudo-random value in [0, 1) per element of ``x``."""
    return _frac(torch.sin(x) * 43758.5453)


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
        gp = cam.ground_points()
        self.g_xy1 = torch.stack([gp["x"], gp["y"], torch.ones_like(gp["x"])], dim=-1).reshape(-1, 3).float()
        dist = gp["dist"].reshape(-1)
        self.g_dist = dist.float()
        fp = gp["footprint"].reshape(-1).clamp(min=1e-3)
        self.g_inv_fp = (1.0 / fp).float()
        # Texture amplitude fades once a pixel covers more than a texture period (anti-alias).
        self.g_tex_att = torch.stack([(1 - fp * max(abs(a), abs(b)) / 3.0).clamp(0, 1) for a, b in _TEX]).float()
        # Far rows (beyond max_range, cut there) fade into the horizon haze.
        rmax = cam.config.max_range
        self.g_far = ((dist - 0.6 * rmax) / (0.4 * rmax)).clamp(0, 1).float()
        gx, gy = gp["x"].reshape(-1), gp["y"].reshape(-1)
        # Low-beam pattern on the ground: bright 5-40 m ahead, +-25 deg, falling off with range.
        ang = torch.atan2(gy, gx)
        beam = torch.exp(-(ang / 0.45) ** 2) * (gx / 6.0).clamp(0, 1) * torch.exp(-((gx - 6.0).clamp(min=0) / 25.0))
        self.g_beam = (1.6 * beam).float()
        self._beam_rgb = torch.tensor([1.0, 0.97, 0.9])[None, :, None]
        self.g_spec_range = (dist / 40.0).clamp(0, 1).float()
        self.g_az = ang.float()
        self.rays = cam.rays.reshape(-1, 3)
        elev = torch.asin(cam.rays[:, W // 2, 2].clamp(-1, 1))
        self.sky_elev = elev[: self.hr].float()
        self.sky_t = (elev[: self.hr].clamp(min=0) / (math.pi / 2)).sqrt().float()
        self.col_az = torch.atan2(cam.rays[self.hr - 1 if self.hr > 0 else 0, :, 1],
                                  cam.rays[self.hr - 1 if self.hr > 0 else 0, :, 0]).float()
        v = torch.arange(H, dtype=torch.float32) + 0.5
        self.row_v = v[:, None]
        self.col_u = torch.arange(W, dtype=torch.float32) + 0.5
        yy, xx = torch.meshgrid(v / H - 0.5, self.col_u / W - 0.5, indexing="ij")
        self.vig = (xx**2 + yy**2).reshape(-1) * 2.0
        self.pix_id = torch.arange(H * W, dtype=torch.float32) * 0.7071 + 1.0

    # -- public -----------------------------------------------------------------------------

    chunk = 16  # poses per inner pass: keeps the working set in cache (about 2x faster than 64)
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

        def work(lo: int) -> None:
            hi = min(B, lo + self.chunk)
            out[lo:hi] = self._render_chunk(roads[lo:hi], scenes[lo:hi], s[lo:hi], d[lo:hi], mu[lo:hi], frame[lo:hi])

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
        return out

    def _render_chunk(self, roads, scenes, s, d, mu, frame) -> Tensor:
        B = len(roads)
        P = torch.stack([sc.params for sc in scenes])  # (B, PARAM_DIM)
        groups = _group(roads)
        X, Y, psi = (torch.empty(B, dtype=torch.float64) for _ in range(3))
        for road, idx in groups:
            X[idx], Y[idx], psi[idx] = road.to_world(s[idx], d[idx], mu[idx])
        fo = self.camera.config.forward_offset
        pose = {"X": X, "Y": Y, "psi": psi, "Xc": X + fo * torch.cos(psi), "Yc": Y + fo * torch.sin(psi)}
        img = torch.empty(B, 3, self.H, self.W)
        el, az = P[:, PARAM_SLICES["sun_el"]], P[:, PARAM_SLICES["sun_az"]] - psi[:, None].float()
        sun = torch.cat([torch.cos(el) * torch.cos(az), torch.cos(el) * torch.sin(az), torch.sin(el)], dim=1)
        cos_sun = sun @ self.rays.T  # (B, H*W): cosine of the angle between pixel ray and sun
        if self.hr > 0:
            img[:, :, : self.hr] = self._sky(P, psi.float(), cos_sun[:, : self.hr * self.W])
        if self.hr < self.H:
            img[:, :, self.hr:] = self._ground(P, groups, pose, az)
        self._objects(img, P, scenes, s, pose)
        return self._camera_effects(img, P, cos_sun, frame)

    # -- stages (channels first: per-pixel masks broadcast over an outer colour axis) --------

    def _sky(self, P: Tensor, psi: Tensor, cos_sun: Tensor) -> Tensor:
        B, hr, W = P.shape[0], self.hr, self.W
        p = lambda name: P[:, PARAM_SLICES[name]]  # noqa: E731
        t = self.sky_t[None, None, :, None]
        hor = p("sky_horizon")[:, :, None, None]
        sky = hor + t * (p("sky_zenith")[:, :, None, None] - hor)  # (B, 3, hr, 1)
        az_w = self.col_az[None, :] + psi[:, None]  # (B, W) world azimuth of each column
        el = self.sky_elev[None, :, None]
        ph = p("cloud_phase")
        clouds = p("cloud_amp")[:, :, None] * (torch.sin(3 * az_w[:, None, :] + 9 * el + ph[:, 0:1, None])
                                               + torch.sin(7 * az_w[:, None, :] - 17 * el + ph[:, 1:2, None]))
        sky = sky + (clouds.clamp(min=0) * (1 - self.sky_t[None, :, None]))[:, None]
        sky = sky + (p("sun_disc") * _sun_glow(cos_sun)).view(B, 1, hr, W) * p("sun_rgb")[:, :, None, None]
        # Hills: a silhouette at the horizon whose height is periodic in world azimuth.
        hp = p("hill_phase")
        top = p("hill_el") + p("hill_amp") * (torch.sin(2 * az_w + hp[:, 0:1]) + 0.5 * torch.sin(5 * az_w + hp[:, 1:2])
                                               + 0.25 * torch.sin(13 * az_w + hp[:, 2:3]))
        hill = ((top[:, None, :] - el) * 400.0).clamp(0, 1)[:, None]  # (B, 1, hr, W)
        hill_rgb = (p("hill_rgb") * (0.6 + 0.4 * p("sun_disc")))[:, :, None, None]
        return torch.lerp(sky, hill_rgb.expand_as(sky), hill)

    def _ground(self, P: Tensor, groups, pose: dict, sun_az: Tensor) -> Tensor:
        B = P.shape[0]
        p = lambda name: P[:, PARAM_SLICES[name]]  # noqa: E731
        Pg = self.g_xy1.shape[0]
        s = torch.empty(B, Pg)
        lat = torch.empty(B, Pg)
        absl = torch.empty(B, Pg)
        for road, idx in groups:
            fld = road_field(road, self.field_cell)
            ax, bx, ay, by = fld.world_to_grid()
            psi, X, Y = pose["psi"][idx], pose["X"][idx], pose["Y"][idx]
            c, sn = torch.cos(psi), torch.sin(psi)
            A = torch.stack([torch.stack([ax * c, ay * sn], -1), torch.stack([-ax * sn, ay * c], -1),
                             torch.stack([ax * X + bx, ay * Y + by], -1)], dim=1).float()  # (n, 3, 2)
            grid = torch.matmul(self.g_xy1, A)  # (n, Pg, 2)
            s[idx], lat[idx], absl[idx] = fld.sample_raw(grid)
        inv_fp = self.g_inv_fp

        def dist_to(c: Tensor) -> Tensor:
            # |l - c|, made safe against the signed-l jump at medial axes: |l - c| >= |l| - |c|
            # holds exactly wherever the field is smooth, and far points keep their true |l|.
            return torch.maximum((lat - c).abs_(), absl - c.abs())

        def line(dist: Tensor, hw: Tensor, alpha: Tensor) -> Tensor:
            # Box filter of a line of half-width hw over the pixel footprint: covered fraction.
            return ((hw - dist).mul_(inv_fp).add_(0.5).clamp_(0, 1)).mul_((2 * hw * inv_fp).clamp_(max=1).mul_(alpha))

        a_e = dist_to(p("edge_c"))
        edge = line((a_e - p("edge_e")).abs_(), p("edge_hw"), p("edge_alpha"))
        cen = line((dist_to(p("center_c")) - p("center_dd")).abs_(), p("center_hw"), p("center_alpha"))
        dash = ((p("dash_duty") - _frac(s / p("dash_period") + p("dash_phase"))) * 30.0).clamp_(0, 1)
        cen = cen * (dash + (p("dash_duty") >= 1).float())
        cen = cen.clamp_(max=1)
        road_e = p("edge_e") + 0.25
        asp = ((road_e - a_e).mul_(inv_fp).add_(0.5)).clamp_(0, 1)
        sh = ((road_e + p("shoulder_w") - a_e).mul_(inv_fp).add_(0.5)).clamp_(0, 1)
        cell = torch.floor(s * (1 / 6.0))
        patch = ((p("patch_prob") - _hash(cell * 12.9898 + p("patch_seed"))) * 1e4).clamp_(0, 1)
        patch = patch * ((1.5 - (lat - (_hash(cell * 4.1414 + 7.0) * 6 - 2)).abs_()) * inv_fp).clamp_(0, 1) * asp
        lines = edge + cen
        w = torch.stack([1 - sh, sh - asp, (asp - patch) * (1 - lines), patch * (1 - lines), edge, cen], dim=1)
        C = torch.stack([p("verge_rgb"), p("shoulder_rgb"), p("asphalt_rgb"), p("patch_rgb"),
                         p("edge_rgb"), p("center_rgb")], dim=2)  # (B, 3, 6)
        albedo = torch.bmm(C, w)  # (B, 3, Pg)
        # Texture: a few sinusoids in (s, l), faded where a pixel spans a period.
        ph = p("tex_phase")
        tex = sum(self.g_tex_att[k] * torch.sin(s * fs + lat * fl + ph[:, k:k + 1]) for k, (fs, fl) in enumerate(_TEX))
        amp = p("tex_verge") + asp * (p("tex_asphalt") - p("tex_verge"))
        shade = 1 + amp * tex * (1 - lines)
        # Shadow bands across the road (trees, poles beside it), blobby edges, random gaps.
        q = (s + lat * p("shadow_shear")) / p("shadow_period") + p("shadow_phase") + 0.06 * torch.sin(1.3 * lat + 0.5 * s)
        band = ((p("shadow_duty") - (_frac(q) - 0.5).abs_() * 2) * 8).clamp_(0, 1)
        band = band * ((_hash(torch.floor(q) * 3.7) - 0.35) * 1e4).clamp_(0, 1)
        sun_up = torch.sin(p("sun_el")).clamp(min=0) + 0.15 * (p("sun_el") > 0).float()
        direct = (1 - band * p("shadow_strength")) * sun_up  # (B, Pg)
        beam = p("headlights") * self.g_beam
        fog = 1 - torch.exp(-(p("fog_density") + 0.002) * self.g_dist)
        keep = 1 - torch.maximum(fog, self.g_far)  # share of the surface left after fog
        # Wet asphalt mirrors the sky and the sun in a streak below it; snow sparkles in glare.
        dz = (self.g_az - sun_az) * (1 / 0.12)
        streak = (1 - dz * dz).clamp_(min=0)
        spec = p("wet") * asp * (0.25 + streak * p("sun_disc") * 1.5) * self.g_spec_range
        sparkle = ((_hash(s * 17.31 + lat * 41.7) - 0.97) * 1e4).clamp_(0, 1) * (1 - sh) * (p("snow") * p("glare"))
        # Colour terms as small matmuls over single-channel maps: broadcasting per-pixel maps
        # against 3 colour channels one term at a time costs far more on CPU.
        light = torch.bmm(torch.stack([p("amb_rgb"), p("sun_rgb"), self._beam_rgb[:, :, 0].expand(B, 3)], dim=2),
                          torch.stack([torch.ones_like(direct), direct, beam], dim=1))
        emit = torch.bmm(torch.stack([p("sky_horizon"), p("sun_rgb"), p("fog_rgb")], dim=2),
                         torch.stack([spec * keep, sparkle * keep, 1 - keep], dim=1))
        col = albedo.mul_(light).mul_((shade * keep)[:, None]).add_(emit)
        return col.view(B, 3, self.H - self.hr, self.W)

    def _objects(self, img: Tensor, P: Tensor, scenes: list[Scene], s: Tensor, pose: dict) -> None:
        B, J, W = len(scenes), _OBJ_WINDOW, self.W
        obj = torch.zeros(B, J, OBJ_DIM)
        valid = torch.zeros(B, J)
        for b, sc in enumerate(scenes):
            n = sc.objects.shape[0]
            if n == 0:
                continue
            start = int(torch.searchsorted(sc._obj_s, torch.tensor([float(s[b]) - _OBJ_BEHIND])))
            take = sc.objects[start:start + J]
            obj[b, : take.shape[0]] = take
            valid[b, : take.shape[0]] = 1.0
        if not bool(valid.any()):
            return
        cam = self.camera
        cp, sp = math.cos(math.radians(cam.config.pitch_deg)), math.sin(math.radians(cam.config.pitch_deg))
        hcam = cam.config.mount_height
        psi = pose["psi"].float()[:, None]
        c, sn = torch.cos(psi), torch.sin(psi)
        rx, ry = obj[..., 1] - pose["Xc"].float()[:, None], obj[..., 2] - pose["Yc"].float()[:, None]
        fw, lf = rx * c + ry * sn, -rx * sn + ry * c  # car-frame offsets from the camera (B, J)
        hw, height = obj[..., 5], obj[..., 6]
        dfx, dfy = obj[..., 3] * c + obj[..., 4] * sn, -obj[..., 3] * sn + obj[..., 4] * c
        billboard = (obj[..., 3] == 0) & (obj[..., 4] == 0)
        rng = torch.sqrt(fw**2 + lf**2).clamp(min=1e-3)
        # Billboards turn their width across the line of sight; facades stay along the road.
        ex = torch.where(billboard, -lf / rng, dfx) * hw
        ey = torch.where(billboard, fw / rng, dfy) * hw
        near = 0.3

        def zmid(f_):  # depth of the quad's mid height [m]
            return f_ * cp - (0.5 * height - hcam) * sp

        f1, l1, f2, l2 = fw - ex, lf - ey, fw + ex, lf + ey
        z1, z2 = zmid(f1), zmid(f2)
        # Clip facades at the near plane so a fence beside the car still draws.
        t1 = ((near - z1) / (z2 - z1)).clamp(0, 1).nan_to_num(0.0) * (z1 < near)
        t2 = ((near - z2) / (z1 - z2)).clamp(0, 1).nan_to_num(0.0) * (z2 < near)
        f1, l1, f2, l2 = f1 + t1 * (f2 - f1), l1 + t1 * (l2 - l1), f2 + t2 * (f1 - f2), l2 + t2 * (l1 - l2)
        z1, z2 = zmid(f1), zmid(f2)
        valid = valid * ((z1 >= near * 0.99) & (z2 >= near * 0.99) & (torch.minimum(z1, z2) < cam.config.max_range)).float()

        def proj(f_, l_):
            u = cam.cx - cam.fx * l_ / zmid(f_)
            v_top = cam.cy + cam.fy * (-f_ * sp - (height - hcam) * cp) / (f_ * cp - (height - hcam) * sp).clamp(min=0.05)
            v_bot = cam.cy + cam.fy * (-f_ * sp + hcam * cp) / (f_ * cp + hcam * sp).clamp(min=0.05)
            return u, 1.0 / zmid(f_), v_top, v_bot

        u1, iz1, ta, ba = proj(f1, l1)
        u2, iz2, tb, bb = proj(f2, l2)
        u = self.col_u[None, None, :]
        lo = (torch.minimum(u1, u2) - 0.5)[..., None]
        hi = (torch.maximum(u1, u2) + 0.5)[..., None]
        cover = ((u - lo) * 1e3).clamp_(0, 1) * ((hi - u) * 1e3).clamp_(0, 1) * valid[..., None]  # (B, J, W)
        du = u2 - u1
        inv_du = 1.0 / torch.where(du.abs() < 1e-6, torch.ones_like(du), du)
        a = ((u - u1[..., None]) * inv_du[..., None]).clamp_(0, 1)
        iz = iz1[..., None] + a * (iz2 - iz1)[..., None]
        key = (iz + 1.0) * cover - 1.0  # uncovered columns: -1
        # The two nearest covering quads per column (topk is slow on CPU; two max passes).
        k0v, k0 = key.max(dim=1)
        key2 = key - torch.zeros_like(key).scatter_(1, k0[:, None], 1e9)
        k1v, k1 = key2.max(dim=1)
        kidx = torch.stack([k0, k1], dim=1)  # nearest first, (B, K, W)
        kval = torch.stack([k0v, k1v], dim=1)

        def g(x):  # gather a per-object (B, J) value for each layer and column -> (B, K, W)
            return torch.gather(x[..., None].expand(-1, -1, W), 1, kidx)

        a_k = torch.gather(a, 1, kidx)
        iz_k = torch.gather(iz, 1, kidx)
        tc = a_k * g(iz2) / iz_k.clamp(min=1e-9)
        top = g(ta) + a_k * g(tb - ta)
        bot = g(ba) + a_k * g(bb - ba)
        typ = g(obj[..., 7])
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
        ok = (kval > 0).float()
        span = bot - top
        # Colour per layer and column: albedo, light, headlights on near objects, fog by depth.
        p = lambda name: P[:, PARAM_SLICES[name]]  # noqa: E731
        idx3 = kidx[:, None].expand(-1, 3, -1, -1)  # (B, 3, K, W)
        main = torch.gather(obj[..., 8:11].transpose(1, 2)[..., None].expand(-1, -1, -1, W), 2, idx3)
        trunk_c = torch.gather(obj[..., 11:14].transpose(1, 2)[..., None].expand(-1, -1, -1, W), 2, idx3)
        depth = 1.0 / iz_k.clamp(min=1e-4)
        lateral = torch.gather(lf[..., None].expand(-1, -1, W), 1, kidx)
        in_beam = (1 - (lateral / (0.45 * depth + 1.0)) ** 2).clamp(min=0)
        sun_up = torch.sin(p("sun_el")).clamp(min=0) * 0.8 + 0.1 * (p("sun_el") > 0).float()
        light = (p("amb_rgb") + sun_up * p("sun_rgb"))[:, :, None, None]
        light = light + (p("headlights")[:, :, None] * 1.2 * torch.exp(-depth / 15.0) * in_beam)[:, None]
        fog = (1 - torch.exp(-(p("fog_density")[:, :, None] + 0.002) * depth))[:, None]
        fog_rgb = p("fog_rgb")[:, :, None, None]
        col1 = torch.lerp(main * light, fog_rgb.expand_as(main), fog)  # (B, 3, K, W)
        col2 = torch.lerp(trunk_c * light, fog_rgb.expand_as(main), fog)
        vK = self.row_v[None] * 4.0  # (1, H, 1); 4 = edge sharpness [1/px]
        for k in (1, 0):  # far layer first
            r1a, r1b = (top + lo1 * span)[:, k, None] * 4.0, (top + hi1 * span)[:, k, None] * 4.0
            r2a, r2b = (top + lo2 * span)[:, k, None] * 4.0, (top + hi2 * span)[:, k, None] * 4.0
            m1 = (vK - r1a).clamp_(0, 1).mul_((r1b - vK).clamp_(0, 1)).mul_(ok[:, k, None])
            m2 = (vK - r2a).clamp_(0, 1).mul_((r2b - vK).clamp_(0, 1)).mul_(ok[:, k, None])
            c1, c2 = col1[:, :, k, None], col2[:, :, k, None]  # (B, 3, 1, W)
            colour = c2 + m1[:, None] * (c1 - c2)
            img.lerp_(colour, (m1 + m2).clamp_(max=1)[:, None])

    def _camera_effects(self, img: Tensor, P: Tensor, cos_sun: Tensor, frame: Tensor) -> Tensor:
        B, _, H, W = img.shape
        p = lambda name: P[:, PARAM_SLICES[name]]  # noqa: E731
        flat = img.view(B, 3, H * W)
        glare = p("glare")
        if bool((glare > 0).any()):
            # Glare: bloom and a veil around the sun that also covers the ground and objects.
            x = (cos_sun - 0.9).clamp_(min=0) * 10
            veil = (cos_sun - 0.2).clamp_(min=0) * 1.25
            bloom = glare * (1.5 * x * x + 0.35 * veil * veil)
            flat += bloom[:, None] * p("sun_rgb")[:, :, None]
        blur = p("blur")[:, 0]
        sel = (blur > 0).nonzero()[:, 0]
        if sel.numel():
            x = img[sel]
            soft = x.clone()
            soft[:, :, 1:-1] = (x[:, :, :-2] + x[:, :, 1:-1] + x[:, :, 2:]) * (1 / 3)
            soft2 = soft.clone()
            soft2[..., 1:-1] = (soft[..., :-2] + soft[..., 1:-1] + soft[..., 2:]) * (1 / 3)
            img[sel] = torch.lerp(x, soft2, blur[sel][:, None, None, None])
        gain = p("exposure") * (1 - p("vignette") * self.vig)
        flat.mul_(gain[:, None])
        # Display transfer: a sqrt curve (about gamma 1/2) keeps dark scenes legible; sensor
        # noise is added after it so its visible strength does not depend on brightness.
        flat.clamp_(0, 1).sqrt_()
        noise = (_hash(self.pix_id * 1.618 + frame[:, None] * 3.1 + p("noise_seed") * 0.37) - 0.5) * (3.46 * p("noise_std"))
        flat.add_(noise[:, None]).clamp_(0, 1).mul_(255.0).add_(0.5)
        return img.permute(0, 2, 3, 1).to(torch.uint8)


def _sun_glow(cos_sun: Tensor) -> Tensor:
    """Sky brightening around the sun: a wide halo and a small disc (polynomial, no exp:
    exp of large negative arguments hits slow denormals on CPU)."""
    halo = (cos_sun - 0.95).clamp(min=0) * 20
    disc = (cos_sun - 0.9995).clamp(min=0) * 2000
    return 0.6 * halo * halo + 3.0 * disc.clamp(max=1)


def _group(roads: list[Road]) -> list[tuple[Road, Tensor]]:
    """Batch indices per distinct road object, in first-seen order."""
    seen: dict[int, tuple[Road, list[int]]] = {}
    for i, r in enumerate(roads):
        seen.setdefault(id(r), (r, []))[1].append(i)
    return [(r, torch.tensor(ix)) for r, ix in seen.values()]
