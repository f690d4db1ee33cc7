"""Batched procedural renderer: a batch of poses in, a batch of uint8 frames out.

Per frame, with everything that depends only on the camera precomputed, four stages in
image order (channels first, per-pixel masks broadcast over an outer colour axis):

1. **Sky** (:mod:`attclf.sim.sky`): rows above the horizon; gradient, clouds, hills, sun glow.
2. **Ground** (:mod:`attclf.sim.ground`): rows below the horizon, shaded from each pixel's
   road coordinates ``(s, l)``.
3. **Objects** (:mod:`attclf.sim.objects`): roadside quads over sky and ground.
4. **Sensor** (:mod:`attclf.sim.sensor`): glare bloom, blur, exposure, vignetting, noise.

All per-frame work is a few dozen tensor ops over the batch; nothing loops over pixels.
Speed (CPU, memory-bound): every full-image elementwise pass costs about the same, so the
code counts passes. Colour terms are small matmuls over single-channel maps (a 3-channel
broadcast pass costs three); terms that only some scenes have (shadows, wet road, snow
sparkle, glare, blur, single-lane edges) run on the frames that have them; hashes of
integer cells are table lookups; sensor noise is a window into a fixed noise bank. A batched
matmul with a tiny inner size (the ground's grid coordinates, K = 3) costs several passes, so
that one is two elementwise planes that round the same way. Road fields are far larger than
the caches: with many distinct roads in a batch (lockstep evaluation) their reads are the
largest single cost (see :mod:`attclf.sim.field`, stored channels-last).
Noise is a function of (pixel, frame, scene), so frames are reproducible without RNG state.

Poses are rendered in chunks of ``chunk`` poses (the working set stays in cache). With
``threads > 1`` a thread pool renders whole chunks in parallel; the renderer never changes
torch's thread settings, so for that mode run torch with one intra-op thread
(``torch.set_num_threads(1)``), or the pool's threads each start their own intra-op team.
The pool does not change frames; a frame does not depend on the other poses of its chunk or on
``chunk`` but for float rounding of batched matmuls (at most one level at a rare pixel).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from attclf.road import Road
from attclf.sim.batch import Params, group_roads, road_runs, to_world_many
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.ground import Ground
from attclf.sim.objects import Objects, object_windows
from attclf.sim.scene import Scene
from attclf.sim.sensor import Sensor
from attclf.sim.sky import Sky


class Renderer:
    """Renders frames of one camera.

    Args:
        camera: camera geometry; image size ``(H, W)`` from it.
        field_cell: road-field cell [m] (see :class:`attclf.sim.field.RoadField`).
        chunk: poses per inner pass (keeps the working set in cache), >= 1.
        threads: chunks rendered in parallel by a thread pool, >= 1 (1: no pool).
    """

    def __init__(self, camera: CameraConfig = CameraConfig(), field_cell: float = 0.5, *, chunk: int = 16,
                 threads: int = 1) -> None:
        for name, value in (("chunk", chunk), ("threads", threads)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"Renderer {name} must be an int >= 1, got {value!r}")
        if not (field_cell > 0):
            raise ValueError(f"Renderer field_cell must be positive [m], got {field_cell!r}")
        self.camera = cam = Camera(camera)
        self.field_cell = field_cell
        self.chunk, self.threads = chunk, threads
        self.H, self.W = cam.shape
        self.hr = cam.horizon_row
        self.rays = cam.rays.reshape(-1, 3)
        self.sky = Sky(cam)
        self.ground = Ground(cam, field_cell)
        self.objects = Objects(cam)
        self.sensor = Sensor(cam)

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
        # Whole-batch work once (not per chunk): world poses (NumPy, one table look-up per road:
        # torch's per-op overhead would be most of the cost), object windows.
        X, Y, psi = (torch.from_numpy(a) for a in to_world_many(roads, s.numpy(), d.numpy(), mu.numpy()))
        fo = self.camera.config.forward_offset
        pose = torch.stack([X, Y, psi, X + fo * torch.cos(psi), Y + fo * torch.sin(psi)], dim=1)
        P = torch.stack([sc.params for sc in scenes])
        obj, valid = object_windows(scenes, s)
        # Poses sorted by road, so that each road's poses in a chunk are one slice.
        permuted = road_runs(roads) is None
        if permuted:
            perm = torch.cat([idx for _, idx in group_roads(roads)])
            order = perm.tolist()
            roads, scenes = [roads[i] for i in order], [scenes[i] for i in order]
            pose, P, obj, valid, frame = pose[perm], P[perm], obj[perm], valid[perm], frame[perm]
        # Projected once for the whole batch: many small ops, per chunk they would cost more
        # than the pixels.
        quads = self.objects.project(pose, obj, valid)

        def work(lo: int) -> None:
            hi = min(B, lo + self.chunk)
            self._render_chunk(roads[lo:hi], Params(P[lo:hi]), pose[lo:hi], None if quads is None else quads[lo:hi],
                               frame[lo:hi], out[lo:hi])

        starts = list(range(0, B, self.chunk))
        if self.threads > 1 and len(starts) > 1:
            with ThreadPoolExecutor(max_workers=min(self.threads, len(starts))) as pool:
                list(pool.map(work, starts))
        else:
            for lo in starts:
                work(lo)
        if permuted:  # (index_select of flat rows: indexing a 4-D uint8 tensor is far slower)
            out = out.view(B, -1).index_select(0, torch.argsort(perm)).view(B, self.H, self.W, 3)
        return out

    def _render_chunk(self, roads, p: Params, pose: Tensor, quads: Tensor | None, frame: Tensor,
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
            self.sky(p, psi, cos_sun[:, : hr * W], out=img[:, :, :hr])
        if hr < H:
            self.ground(p, roads, pose, az, out=img[:, :, hr:].view(B, 3, (H - hr) * W))
        self.objects.draw(img, p, quads)
        self.sensor(img, p, cos_sun, glare, frame, dst)
