"""Static obstacles on the road: parked cars, vans and cones, drawn by the scene seed.

An obstacle is a box standing on the road, aligned with it, in the curvilinear frame:

=================  =====  =============================================================
field              unit   meaning
=================  =====  =============================================================
``s_o``            m      arc length of its centre
``d_o``            m      lateral offset of its centre (left positive, lane centre 0)
``half_length``    m      half its extent along the road
``half_width``     m      half its extent across the road
=================  =====  =============================================================

(:data:`attclf.clf.barrier.OBSTACLE_DIM` columns; the barrier grows the half-extents by the
car's own half-size and a margin.) Obstacles stand partly in the ego lane, on either side, so
the car must swerve within the road or brake. The renderer sees them as opaque vertical faces
(the rear face and both sides) among the scene's roadside objects (:func:`with_obstacles`): they
take the scene's light, fog and headlights and occlude what lies behind them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from attclf.clf.barrier import OBSTACLE_DIM, Footprint, inflate
from attclf.road import Road
from attclf.sim.roadside import BUILDING, OBJ_DIM, POLE
from attclf.sim.scene import Scene
from attclf.state import MU, D, S

__all__ = ["KINDS", "ObstacleConfig", "Obstacles", "clearance", "collides", "contact", "draw_obstacles",
           "obstacle_quads", "obstacle_slots", "relative", "with_obstacles"]

KINDS = ("car", "van", "cone")
# Per kind: (half_length, half_width, height) ranges [m] and body colours (linear RGB).
_SIZES = {"car": ((2.0, 2.4), (0.85, 0.95), (1.4, 1.6)), "van": ((2.5, 3.0), (1.0, 1.1), (2.0, 2.6)),
          "cone": ((0.2, 0.25), (0.2, 0.25), (0.6, 0.8))}
_COLOURS = {"car": ((0.6, 0.05, 0.04), (0.08, 0.1, 0.3), (0.7, 0.7, 0.72), (0.05, 0.05, 0.05)),
            "van": ((0.85, 0.85, 0.85), (0.5, 0.5, 0.52)), "cone": ((0.9, 0.3, 0.02),)}


@dataclass(frozen=True)
class ObstacleConfig:
    """How obstacles are drawn.

    Attributes:
        count: obstacles per road (0 disables them).
        first_s: arc length of the first obstacle's centre, range [m].
        spacing: gap between consecutive obstacles' centres, range [m].
        intrusion: how far each obstacle reaches into the ego lane from its side, range [m]
            (the lane is ``[-w/2, w/2]``; an intrusion ``e`` puts the obstacle's inner edge at
            ``w/2 - e`` on its side).
        p_kind: probabilities of car, van, cone.
    """

    count: int = 2
    first_s: tuple[float, float] = (40.0, 60.0)
    spacing: tuple[float, float] = (60.0, 90.0)
    intrusion: tuple[float, float] = (0.8, 1.6)
    p_kind: tuple[float, float, float] = (0.5, 0.3, 0.2)

    def __post_init__(self) -> None:
        if not (isinstance(self.count, int) and 0 <= self.count <= 8):
            raise ValueError(f"ObstacleConfig.count must be an int in [0, 8], got {self.count!r}")
        for name in ("first_s", "spacing", "intrusion"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"ObstacleConfig.{name} must be a range 0 <= lo <= hi, got {(lo, hi)!r}")
        if len(self.p_kind) != len(KINDS) or min(self.p_kind) < 0 or not sum(self.p_kind) > 0:
            raise ValueError(f"ObstacleConfig.p_kind must be {len(KINDS)} non-negative weights, got {self.p_kind!r}")


@dataclass(frozen=True)
class Obstacles:
    """The obstacles of one road.

    Attributes:
        truths: ``(K, 4)`` float64 = ``(s_o, d_o, half_length, half_width)`` [m], sorted by ``s_o``.
        kinds: ``(K,)`` names from :data:`KINDS`.
        heights: ``(K,)`` [m].
        colours: ``(K, 3)`` linear RGB.
    """

    truths: np.ndarray
    kinds: tuple[str, ...]
    heights: np.ndarray
    colours: np.ndarray

    @classmethod
    def none(cls) -> Obstacles:
        return cls(np.zeros((0, OBSTACLE_DIM)), (), np.zeros(0), np.zeros((0, 3)))

    def __len__(self) -> int:
        return len(self.kinds)


def draw_obstacles(seed: int, road: Road, config: ObstacleConfig = ObstacleConfig()) -> Obstacles:
    """The obstacles of ``road`` from ``seed`` (its own stream: the scene's draw is unchanged)."""
    if config.count == 0:
        return Obstacles.none()
    rng = np.random.default_rng([seed, 0x0B57])
    p = np.asarray(config.p_kind) / sum(config.p_kind)
    rows, kinds, heights, colours = [], [], [], []
    s = rng.uniform(*config.first_s)
    for _ in range(config.count):
        if s > road.length - 20.0:
            break
        kind = KINDS[int(rng.choice(len(KINDS), p=p))]
        (hl_lo, hl_hi), (hw_lo, hw_hi), (h_lo, h_hi) = _SIZES[kind]
        hl, hw, height = rng.uniform(hl_lo, hl_hi), rng.uniform(hw_lo, hw_hi), rng.uniform(h_lo, h_hi)
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        inner = 0.5 * road.width - rng.uniform(*config.intrusion)
        rows.append((s, side * (inner + hw), hl, hw))
        kinds.append(kind)
        heights.append(height)
        palette = _COLOURS[kind]
        colours.append(palette[int(rng.integers(len(palette)))])
        s += rng.uniform(*config.spacing)
    return Obstacles(np.asarray(rows, dtype=np.float64).reshape(-1, OBSTACLE_DIM), tuple(kinds),
                     np.asarray(heights, dtype=np.float64), np.asarray(colours, dtype=np.float64).reshape(-1, 3))


def obstacle_quads(obstacles: Obstacles, road: Road) -> torch.Tensor:
    """The renderer's object records ``(3K, OBJ_DIM)`` float32 of every obstacle: its rear face
    across the road and its two sides along it, as opaque facades (cones: one billboard)."""
    rows = []
    for (s_o, d_o, hl, hw), kind, height in zip(obstacles.truths, obstacles.kinds, obstacles.heights):
        if kind == "cone":
            rows.append((s_o, d_o, 0.0, hw, height, POLE, 0.0))
            continue
        rows.append((s_o - hl, d_o, 1.0, hw, height, BUILDING, math.pi / 2))  # rear face, across the road
        for sign in (1.0, -1.0):
            rows.append((s_o, d_o + sign * hw, 1.0, hl, height, BUILDING, 0.0))  # sides, along the road
    if not rows:
        return torch.zeros((0, OBJ_DIM), dtype=torch.float32)
    a = np.asarray(rows, dtype=np.float64)
    owner = np.repeat(np.arange(len(obstacles)), [1 if k == "cone" else 3 for k in obstacles.kinds])
    st = torch.as_tensor(a[:, 0])
    x, y, phi = road.to_world(st, torch.as_tensor(a[:, 1]), torch.zeros_like(st))
    turn = phi + torch.as_tensor(a[:, 6])
    out = np.zeros((a.shape[0], OBJ_DIM))
    out[:, 0], out[:, 1], out[:, 2] = a[:, 0], x.numpy(), y.numpy()
    out[:, 3] = (torch.as_tensor(a[:, 2]) * torch.cos(turn)).numpy()
    out[:, 4] = (torch.as_tensor(a[:, 2]) * torch.sin(turn)).numpy()
    out[:, 5], out[:, 6], out[:, 7] = a[:, 3], a[:, 4], a[:, 5]
    # The side faces a little darker than the rear: the box reads as a box under flat light.
    shade = np.where(a[:, 6] == 0.0, 0.8, 1.0)[:, None]
    out[:, 8:11] = obstacles.colours[owner] * shade
    out[:, 11:14] = 0.5 * obstacles.colours[owner]
    return torch.as_tensor(out, dtype=torch.float32)


def with_obstacles(scene: Scene, obstacles: Obstacles, road: Road) -> Scene:
    """``scene`` with the obstacles' faces among its roadside objects (sorted by ``s``)."""
    if len(obstacles) == 0:
        return scene
    objects = torch.cat((scene.objects, obstacle_quads(obstacles, road)))
    order = torch.as_tensor(np.argsort(objects[:, 0].numpy(), kind="stable"))
    return replace(scene, objects=objects[order], values={**scene.values, "n_obstacles": len(obstacles)})


def relative(obstacles: Obstacles, x: np.ndarray) -> np.ndarray:
    """Obstacle positions relative to the car ``x (5,)``: ``(K, 4)`` = ``(s_o - s, d_o - d,
    half_length, half_width)`` [m], the curvilinear frame's truths a policy's heads estimate."""
    rel = obstacles.truths.copy()
    rel[:, 0] -= x[S]
    rel[:, 1] -= x[D]
    return rel


def obstacle_slots(rel: np.ndarray, n: int, footprint: Footprint = Footprint()) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` obstacle slots a policy sees: the nearest obstacles not yet passed, nearest first.

    Args:
        rel: ``(K, 4)`` = ``(s_o - s, d_o - d, half_length, half_width)`` [m] (:func:`relative`).
        n: slots.
        footprint: an obstacle counts as not passed while its barrier box (grown by this
            footprint, :func:`attclf.clf.barrier.inflate`) reaches the car's centre or lies ahead,
            the NMPC expert's rule for its own slots.

    Returns:
        ``slots (n, 4)`` float64 (``rel``'s columns; zeros in empty slots) and ``present (n,)`` bool.
    """
    rel = np.asarray(rel, dtype=np.float64).reshape(-1, OBSTACLE_DIM)
    grown = inflate(rel, footprint)
    ahead = rel[grown[:, 0] + grown[:, 2] >= 0.0]
    ahead = ahead[np.argsort(ahead[:, 0], kind="stable")][:n]
    slots, present = np.zeros((n, OBSTACLE_DIM)), np.zeros(n, dtype=bool)
    slots[:len(ahead)], present[:len(ahead)] = ahead, True
    return slots, present


def _gaps(x: np.ndarray, obstacles: Obstacles, footprint: Footprint) -> tuple[np.ndarray, np.ndarray]:
    """Signed gaps ``(K,)`` [m] along ``s`` and across ``d`` between the car's road-aligned
    bounding box and each obstacle box (negative: the extents overlap on that axis)."""
    c, s_ = abs(math.cos(x[MU])), abs(math.sin(x[MU]))
    hl, hw = footprint.half_length + footprint.margin, footprint.half_width + footprint.margin
    ext_s, ext_d = hl * c + hw * s_, hl * s_ + hw * c
    t = obstacles.truths
    return np.abs(t[:, 0] - x[S]) - (t[:, 2] + ext_s), np.abs(t[:, 1] - x[D]) - (t[:, 3] + ext_d)


def collides(x: np.ndarray, obstacles: Obstacles, footprint: Footprint = Footprint(margin=0.0)) -> np.ndarray:
    """Which obstacles the car's footprint overlaps, ``(K,)`` bool.

    The car is a rectangle turned by its heading error ``mu`` against the road; it is tested
    by its road-aligned bounding box, which overlaps an obstacle box iff both the ``s`` and the
    ``d`` extents overlap (exact for ``mu = 0``, conservative by ``O(|mu|)`` otherwise).
    """
    gap_s, gap_d = _gaps(x, obstacles, footprint)
    return (gap_s < 0) & (gap_d < 0)


def clearance(x: np.ndarray, obstacles: Obstacles, footprint: Footprint = Footprint(margin=0.0)) -> np.ndarray:
    """Distance ``(K,)`` [m] from the car's footprint (the bounding box of :func:`collides`) to
    each obstacle box, in the curvilinear frame (``s`` and ``d`` taken as lengths, i.e. the road's
    curvature ignored over the gap); 0 where they overlap."""
    gap_s, gap_d = _gaps(x, obstacles, footprint)
    return np.hypot(np.maximum(gap_s, 0.0), np.maximum(gap_d, 0.0))


def contact(x: np.ndarray, obstacles: Obstacles) -> tuple[bool, float]:
    """Whether the car at ``x (5,)`` collides with any obstacle, and its clearance to the
    nearest [m] (``inf`` for a road without obstacles): what the environment reports per step."""
    if len(obstacles) == 0:
        return False, math.inf
    return bool(collides(x, obstacles).any()), float(clearance(x, obstacles).min())
