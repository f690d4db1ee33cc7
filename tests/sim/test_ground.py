"""The ground stage's field reads against a plain reference: one matmul to grid coordinates and
grid_sample on a contiguous field, per pose."""

import numpy as np
import torch

from attclf.road import Road
from attclf.sim.camera import Camera, CameraConfig
from attclf.sim.field import road_field
from attclf.sim.ground import Ground


def test_field_reads_equal_a_matmul_and_grid_sample_per_pose():
    cam = Camera(CameraConfig(height=24, width=60))
    ground = Ground(cam, 0.5)
    roads = [Road.random(k) for k in range(3)]
    batch = [roads[k] for k in (0, 0, 1, 2, 2)]  # sorted runs of poses per road
    g = np.random.default_rng(2)
    n = len(batch)
    X, Y, psi = (torch.tensor(g.uniform(lo, hi, n)) for lo, hi in ((-50, 300), (-50, 300), (-3, 3)))
    pose = torch.stack([X, Y, psi, X, Y], dim=1)
    for order in (range(n), (3, 0, 4, 2, 1)):  # runs, then interleaved roads
        rr, pp = [batch[i] for i in order], pose[list(order)]
        s, lat, absl = ground._sample_field(rr, pp)
        for b, road in enumerate(rr):
            fld = road_field(road, 0.5)
            ax, bx, ay, by = fld.world_to_grid()
            c, sn = torch.cos(pp[b, 2]), torch.sin(pp[b, 2])
            A = torch.stack([ax * c, ay * sn, -ax * sn, ay * c, ax * pp[b, 0] + bx, ay * pp[b, 1] + by]).view(3, 2)
            grid = torch.matmul(ground.g_xy1, A.float())[None, None]
            ref = torch.nn.functional.grid_sample(fld.tex.contiguous(), grid, mode="bilinear", padding_mode="border",
                                                  align_corners=True)[0, :, 0]
            assert torch.equal(torch.stack([s[b], lat[b], absl[b]]), ref), b
    assert float(s.std()) > 1.0  # the poses see different parts of their roads
