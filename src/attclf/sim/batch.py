"""What the render stages share: a batch's scene parameters, poses grouped by road, hashes."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from attclf.road import Road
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


def group_roads(roads: list[Road]) -> list[tuple[Road, Tensor]]:
    """Batch indices per distinct road object, in first-seen order."""
    seen: dict[int, tuple[Road, list[int]]] = {}
    for i, r in enumerate(roads):
        seen.setdefault(id(r), (r, []))[1].append(i)
    return [(r, torch.tensor(ix)) for r, ix in seen.values()]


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
