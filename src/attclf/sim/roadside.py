"""Roadside objects of a scene: the object record, the object types, and where a scene's
objects stand along its road (:func:`draw_objects`, one of :func:`attclf.sim.scene.draw_scene`'s
stages; :mod:`attclf.sim.objects` draws them)."""

from __future__ import annotations

import numpy as np
import torch

from attclf.road import Road, choice_cdf, weighted_index

# Object types; the renderer draws each from its quad with a type-specific silhouette.
TREE, CONIFER, POLE, BUILDING, FENCE = range(5)

# Object record columns (float32): world base centre, facade direction (zero for
# billboards that always face the camera), size, type and two colours (main, trunk).
OBJ_FIELDS = ("s", "x", "y", "dir_x", "dir_y", "half_w", "height", "type", "r1", "g1", "b1", "r2", "g2", "b2")
OBJ_DIM = len(OBJ_FIELDS)


def jitter(rng: np.random.Generator, rgb, amount: float) -> tuple:
    """``rgb`` (linear [0, 1]) with each channel scaled by ``1 + U(-amount, amount)``, clipped to
    [0, 1]: how a scene draws its colours and its objects' colours."""
    # Scalar min/max, not np.clip: the same values at a twentieth of the cost per call.
    return tuple(min(max(float(c * (1 + rng.uniform(-amount, amount))), 0.0), 1.0) for c in rgb)


def draw_objects(rng, road: Road, environment: str, season: str, v: dict, density: float,
                 randomize: bool) -> torch.Tensor:
    """Roadside objects along both sides of ``road`` as ``(N, OBJ_DIM)`` float32, sorted by s."""
    rows: list[list[float]] = []
    if density <= 0:
        return torch.zeros((0, OBJ_DIM), dtype=torch.float32)
    # (mean gap [m], type weights tree, conifer, pole, building, fence) per environment
    gap, weights = {"rural": (14.0, (0.45, 0.2, 0.25, 0.02, 0.08)),
                    "forest": (6.0, (0.35, 0.6, 0.05, 0.0, 0.0)),
                    "suburban": (12.0, (0.3, 0.05, 0.2, 0.3, 0.15)),
                    "open": (30.0, (0.3, 0.1, 0.5, 0.1, 0.0))}[environment]
    cdf = choice_cdf(np.asarray(weights) / sum(weights))
    road_left = road.width * (1.5 if v["edge_c"] > 0 else 0.5)
    road_right = -0.5 * road.width
    clear = v["shoulder_w"] + 1.0
    leaf = {"summer": (0.14, 0.30, 0.09), "autumn": (0.62, 0.36, 0.08), "winter": (0.33, 0.28, 0.24)}[season]
    snowy = v["snow"] > 0
    for side in (1.0, -1.0):
        s = -30.0 + rng.exponential(gap / density)
        while s < road.length + 60.0:
            kind = weighted_index(rng, cdf)
            edge = road_left if side > 0 else road_right
            if kind == FENCE:
                # A fence is a run of straight panels along the road.
                lat = edge + side * (clear + rng.uniform(0.5, 3.0))
                colour = jitter(rng, (0.42, 0.34, 0.24) if rng.uniform() < 0.6 else (0.6, 0.6, 0.6), 0.2)
                for _ in range(int(rng.integers(4, 16))):
                    rows.append([s + 1.5, lat, 1.0, 1.5, rng.uniform(1.0, 1.5), FENCE, *colour, *colour])
                    s += 3.0
            else:
                if kind == TREE:
                    lat, hw, h = rng.uniform(1.0, 12.0), rng.uniform(1.2, 3.0), rng.uniform(4.0, 11.0)
                    main = jitter(rng, leaf, 0.25)
                    trunk = (0.25, 0.18, 0.12)
                elif kind == CONIFER:
                    lat, hw, h = rng.uniform(1.0, 15.0), rng.uniform(1.0, 2.2), rng.uniform(5.0, 16.0)
                    main = jitter(rng, (0.07, 0.18, 0.08) if not snowy else (0.45, 0.5, 0.5), 0.25)
                    trunk = (0.22, 0.16, 0.11)
                elif kind == POLE:
                    lat, hw, h = rng.uniform(0.3, 2.5), rng.uniform(0.1, 0.16), rng.uniform(6.0, 10.0)
                    main = trunk = jitter(rng, (0.35, 0.28, 0.22) if rng.uniform() < 0.5 else (0.55, 0.55, 0.55), 0.1)
                else:
                    lat, hw, h = rng.uniform(5.0, 20.0), rng.uniform(4.0, 12.0), rng.uniform(4.0, 12.0)
                    main = jitter(rng, [(0.55, 0.5, 0.45), (0.6, 0.3, 0.22), (0.75, 0.75, 0.7),
                                         (0.35, 0.38, 0.45)][int(rng.integers(4))], 0.15)
                    trunk = tuple(0.6 * x for x in main)
                lat = edge + side * (clear + lat + (hw if kind == BUILDING else 0.3))
                rows.append([s, lat, 1.0 if kind == BUILDING else 0.0, hw, h, kind, *main, *trunk])
            s += rng.exponential(gap / density) + 1.0
    if not rows:
        return torch.zeros((0, OBJ_DIM), dtype=torch.float32)
    a = np.asarray(rows, dtype=np.float64)
    a = a[np.argsort(a[:, 0], kind="stable")]
    st = torch.as_tensor(a[:, 0])
    x, y, phi = road.to_world(st, torch.as_tensor(a[:, 1]), torch.zeros_like(st))
    facade = torch.as_tensor(a[:, 2])
    out = np.zeros((a.shape[0], OBJ_DIM))
    out[:, 0], out[:, 1], out[:, 2] = a[:, 0], x.numpy(), y.numpy()
    out[:, 3], out[:, 4] = (facade * torch.cos(phi)).numpy(), (facade * torch.sin(phi)).numpy()
    out[:, 5:] = a[:, 3:]
    return torch.as_tensor(out, dtype=torch.float32)
