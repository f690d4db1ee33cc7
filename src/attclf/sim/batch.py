"""What the render stages share: a batch's scene parameters, poses grouped by road and their
world poses, hashes."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from attclf.road import Road, arc_np, wrap_angle
from attclf.sim.scene import PARAM_LAYOUT, PARAM_SLICES


def frac(x: Tensor) -> Tensor:
    """Fractional part ``x - floor(x)`` in [0, 1)."""
    return x - torch.floor(x)


def hash01(x: Tensor) -> Tensor:
    """Cheap deterministic pseudo-random value in [0, 1) per element of ``x``."""
    return frac(torch.sin(x) * 43758.5453)


class Params:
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


def _groups(roads: list[Road]) -> list[tuple[Road, list[int]]]:
    """Batch indices per distinct road object, in first-seen order."""
    seen: dict[int, tuple[Road, list[int]]] = {}
    for i, r in enumerate(roads):
        seen.setdefault(id(r), (r, []))[1].append(i)
    return list(seen.values())


def group_roads(roads: list[Road]) -> list[tuple[Road, Tensor]]:
    """Batch indices per distinct road object, in first-seen order."""
    return [(r, torch.tensor(ix)) for r, ix in _groups(roads)]


def to_world_many(roads: list[Road], s, d, mu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`Road.to_world_np` of pose ``j`` ``(s, d, mu)[j]`` ``(B,)`` on ``roads[j]``, the
    same numbers; one table look-up per distinct road, the arithmetic once for the batch."""
    s, d, mu = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (s, d, mu))
    groups = _groups(roads)
    if len(groups) == 1:  # one road (a single env's frame): its own call, no gathering
        return roads[0].to_world_np(s, d, mu)
    cells = np.empty((5, s.size))
    for road, idx in groups:
        cells[:, idx] = road.cells_np(s[idx])
    xc, yc, phi = arc_np(s, *cells)
    return xc - d * np.sin(phi), yc + d * np.cos(phi), wrap_angle(phi + mu)


def road_runs(roads: list[Road]) -> list[tuple[Road, int, int]] | None:
    """``(road, lo, hi)`` per distinct road when each road's poses are one slice ``lo:hi``
    (as :meth:`attclf.sim.render.Renderer.render` sorts them), else ``None`` (plain Python:
    no small tensor ops)."""
    runs: list[tuple[Road, int, int]] = []
    for i, r in enumerate(roads):
        if runs and runs[-1][0] is r:
            runs[-1] = (r, runs[-1][1], i + 1)
        else:
            runs.append((r, i, i + 1))
    return runs if len({id(r) for r, _, _ in runs}) == len(runs) else None
