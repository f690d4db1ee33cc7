"""Roadside objects: vertical quads projected per column, the two nearest drawn per column.

Billboards (trees, poles) turn their width across the line of sight; facades (buildings, fence
panels) stay along the road. Per column the two nearest quads are drawn, far first, each as up
to two row intervals (crown and trunk, rails ...), so near objects occlude far ones and the
ground, and move with parallax. The projection runs once per batch (:meth:`Objects.project`),
the drawing per chunk of poses (:meth:`Objects.draw`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from attclf.sim.batch import Params, frac
from attclf.sim.camera import Camera
from attclf.sim.roadside import CONIFER, FENCE, OBJ_DIM, TREE
from attclf.sim.scene import Scene

# Roadside objects considered per pose (a window in s).
_OBJ_WINDOW = 32
_OBJ_BEHIND = 15.0  # [m] objects this far behind the car's s still enter the window
# Fields of a projected quad record, the last axis of :meth:`Objects.project`'s output: column
# range, first column and inverse column span, inverse depth at the ends, top and bottom rows
# at the ends, object type, lateral offset [m], main and trunk albedo.
QUAD_FIELDS = ("lo", "hi", "u1", "inv_du", "iz1", "diz", "iz2", "top1", "dtop", "bot1", "dbot", "type", "lateral",
               "main_r", "main_g", "main_b", "trunk_r", "trunk_g", "trunk_b")


class Objects:
    """The object stage of one camera."""

    def __init__(self, cam: Camera) -> None:
        self.camera = cam
        self.H, self.W = cam.shape
        self.row_v = (torch.arange(self.H, dtype=torch.float32) + 0.5)[:, None]
        self.col_u = torch.arange(self.W, dtype=torch.float32) + 0.5

    def project(self, pose: Tensor, obj: Tensor, valid: Tensor) -> Tensor | None:
        """Project the object windows ``obj (B, J, OBJ_DIM)`` once for the whole batch (many
        small ops: per chunk they would cost more than the pixels). Returns ``(B, J, Q)``
        records (fields :data:`QUAD_FIELDS`) or None when no pose sees an object."""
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

    def draw(self, img: Tensor, p: Params, quads: Tensor | None) -> None:
        """Draw the two nearest roadside objects per column into ``img (B, 3, H, W)``;
        ``quads (B, J, Q)`` from :meth:`project`."""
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
        post = frac(tc * 2.0 + 0.05) < 0.1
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
            row0, row1 = max(0, int(ends[0] / 4.0 - 1)), min(self.H, int(ends[1] / 4.0 + 2))
            if row0 >= row1:
                continue
            v = vK[:, row0:row1]
            m1 = box_coverage(v, r1a[:, k, None], r1b[:, k, None])  # (B, hi - lo, W)
            m2 = box_coverage(v, r2a[:, k, None], r2b[:, k, None])
            c1, c2 = col1[:, :, k, None], col2[:, :, k, None]  # (B, 3, 1, W)
            colour = torch.addcmul(c2, m1[:, None], c1 - c2)
            img[:, :, row0:row1].lerp_(colour, m1.add_(m2).clamp_(max=1)[:, None])


def box_coverage(v: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Coverage of the rows ``v (1, H, 1)`` by intervals ``[a, b]`` ``(B, 1, W)``, ``b >= a``,
    each edge ramped over one unit: ``clamp(v - a) - clamp(v - b)`` -> ``(B, H, W)``."""
    m = torch.sub(v, a).clamp_(0, 1)
    return m.sub_(torch.sub(v, b).clamp_(0, 1))


def object_windows(scenes: list[Scene], s: Tensor) -> tuple[Tensor, Tensor]:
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
