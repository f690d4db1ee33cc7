"""Roads: a curvature profile ``kappa(s)`` and the centerline it draws.

A road is a piecewise-linear curvature profile over arc length: constant pieces are
circular arcs (or straights), linear pieces are clothoid transitions. The centerline
``(x(s), y(s), phi(s))`` follows by integrating ``phi' = kappa``, ``x' = cos(phi)``,
``y' = sin(phi)`` from the origin, heading east.

Curvilinear coordinates are those of :mod:`attclf.dynamics`: ``d`` is measured along the
left normal ``n = (-sin(phi), cos(phi))`` and ``mu = psi - phi`` is wrapped to ``(-pi, pi]``.

Beyond ``[0, length]`` the road continues with its end curvature (a straight, for roads made
by :meth:`Road.random`), so a car that drives past the end still has a well-defined road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor


@dataclass(frozen=True)
class RoadConfig:
    """How :meth:`Road.random` draws roads.

    Attributes:
        length: total arc length [m].
        width: road width [m]; the lane is the whole road (the car drives on its centre).
        kappa_gentle: range of ``|kappa|`` for gentle curves [1/m].
        kappa_sharp: range of ``|kappa|`` for sharp curves [1/m].
        segment_length: range of the length of one straight or arc [m].
        transition_length: range of the length of a clothoid transition [m].
        lead_in: straight at the start [m], where episodes begin.
        weights: relative frequency of straight, gentle, sharp and S-bend segments.
        grid_step: spacing of the centerline table [m].
        min_clearance: smallest distance between road sections more than 40 m of arc length
            apart [m]; roads closer to themselves are redrawn.
        max_attempts: draws before giving up on a self-avoiding road.
    """

    length: float = 500.0
    width: float = 4.0
    kappa_gentle: tuple[float, float] = (0.005, 0.03)
    kappa_sharp: tuple[float, float] = (0.04, 0.1)
    segment_length: tuple[float, float] = (20.0, 60.0)
    transition_length: tuple[float, float] = (5.0, 25.0)
    lead_in: float = 10.0
    weights: tuple[float, float, float, float] = (0.25, 0.35, 0.2, 0.2)
    grid_step: float = 0.05
    min_clearance: float = 15.0
    max_attempts: int = 200

    def __post_init__(self) -> None:
        if self.min_clearance < 0 or self.max_attempts < 1:
            raise ValueError(f"RoadConfig needs min_clearance >= 0 and max_attempts >= 1, got {self}")
        if not self.length > 0 or not self.width > 0 or not self.grid_step > 0:
            raise ValueError(f"RoadConfig needs positive length, width and grid_step, got {self}")
        for name in ("kappa_gentle", "kappa_sharp", "segment_length", "transition_length"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"RoadConfig.{name} must be an ordered non-negative range, got {(lo, hi)}")
        if len(self.weights) != 4 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise ValueError(f"RoadConfig.weights must be 4 non-negative numbers, got {self.weights}")


def choice_cdf(p) -> np.ndarray:
    """The normalised cumulative weights that :func:`weighted_index` draws from."""
    cdf = np.asarray(p, dtype=np.float64).cumsum()
    cdf /= cdf[-1]
    return cdf


def weighted_index(rng: np.random.Generator, cdf: np.ndarray) -> int:
    """An index drawn with weights ``p`` (``cdf = choice_cdf(p)``): the draw and the stream of
    ``rng.choice(len(p), p=p)`` (NumPy's algorithm: one uniform, a search in the cdf),
    without its argument checks, which cost 10x the draw."""
    return int(cdf.searchsorted(rng.random(), side="right"))


def wrap_angle(a):
    """Wrap angles [rad] to ``(-pi, pi]``; numpy arrays or torch tensors."""
    if isinstance(a, Tensor):
        return torch.remainder(a + math.pi, 2 * math.pi) - math.pi
    return np.remainder(np.asarray(a) + math.pi, 2 * math.pi) - math.pi


def arc_np(s: np.ndarray, s0: np.ndarray, k0: np.ndarray, phi0: np.ndarray, x0: np.ndarray,
            y0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centerline ``(x, y, phi)`` at ``s`` on the circular arcs of curvature ``k0`` that leave the
    table points ``(x0, y0)`` at ``s0`` with heading ``phi0`` (NumPy, elementwise)."""
    t = s - s0
    half = 0.5 * k0 * t
    with np.errstate(invalid="ignore", divide="ignore"):
        chord = t * np.where(np.abs(half) > 1e-6, np.sin(half) / np.where(half == 0, 1.0, half), 1.0 - half**2 / 6)
    return x0 + chord * np.cos(phi0 + half), y0 + chord * np.sin(phi0 + half), phi0 + k0 * t


@dataclass(frozen=True, eq=False)
class Road:
    """A road from curvature knots ``(s_k, kappa_k)``, linearly interpolated in between.

    Attributes:
        knots_s: increasing arc lengths, first 0, last the road length [m], shape ``(K,)``.
        knots_kappa: curvature at the knots [1/m], shape ``(K,)``.
        width: road width [m].
        grid_step: spacing of the centerline table [m].
    """

    knots_s: np.ndarray
    knots_kappa: np.ndarray
    width: float = 4.0
    grid_step: float = 0.05
    _grid: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        ks = np.asarray(self.knots_s, dtype=np.float64)
        kk = np.asarray(self.knots_kappa, dtype=np.float64)
        if ks.ndim != 1 or ks.shape != kk.shape or ks.size < 2:
            raise ValueError(f"Road needs 1-D knots of equal length >= 2, got {ks.shape} and {kk.shape}")
        if not (np.all(np.isfinite(ks)) and np.all(np.isfinite(kk))):
            raise ValueError("Road knots must be finite")
        if ks[0] != 0 or np.any(np.diff(ks) <= 0):
            raise ValueError(f"Road knots_s must start at 0 and increase strictly, got {ks}")
        if not self.width > 0:
            raise ValueError(f"Road width must be positive, got {self.width!r}")
        object.__setattr__(self, "knots_s", ks)
        object.__setattr__(self, "knots_kappa", kk)
        object.__setattr__(self, "_grid", self._integrate())

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def straight(cls, length: float = 500.0, width: float = 4.0) -> Road:
        return cls(np.array([0.0, length]), np.zeros(2), width)

    @classmethod
    def arc(cls, kappa: float, length: float = 500.0, width: float = 4.0) -> Road:
        """A road of constant curvature ``kappa`` [1/m]."""
        return cls(np.array([0.0, length]), np.full(2, float(kappa)), width)

    @classmethod
    def random(cls, seed: int, config: RoadConfig = RoadConfig()) -> Road:
        """Draw a road: a lead-in straight, then straights, gentle and sharp curves and
        S-bends joined by clothoid transitions, ending on a straight.

        Curves turn back towards the initial heading once the road has turned more than
        60 degrees, and a road that comes within ``config.min_clearance`` of itself is
        redrawn (from the same seed's stream), so roads never cross themselves: a crossing
        would put a second road section in the camera's view.
        """
        rng = np.random.default_rng(seed)
        for _ in range(config.max_attempts):
            road = cls._draw(rng, config)
            if road.clears(config.min_clearance):
                return road
        raise RuntimeError(f"no self-avoiding road after {config.max_attempts} draws for seed {seed}; "
                           f"loosen RoadConfig (length {config.length}, kappa_sharp {config.kappa_sharp})")

    @classmethod
    def _draw(cls, rng: np.random.Generator, c: RoadConfig) -> Road:
        s, kappa = [0.0, c.lead_in], [0.0, 0.0]
        heading = 0.0
        cdf = choice_cdf(np.asarray(c.weights, dtype=np.float64) / sum(c.weights))

        def ramp_to(target: float) -> None:
            nonlocal heading
            length = rng.uniform(*c.transition_length)
            heading += 0.5 * (kappa[-1] + target) * length
            s.append(s[-1] + length)
            kappa.append(target)

        def hold(length: float) -> None:
            nonlocal heading
            heading += kappa[-1] * length
            s.append(s[-1] + length)
            kappa.append(kappa[-1])

        def turn_sign() -> float:
            if abs(heading) > math.pi / 3:
                return -math.copysign(1.0, heading)
            return float(rng.choice([-1.0, 1.0]))

        while s[-1] < c.length:
            kind = weighted_index(rng, cdf)
            sign = turn_sign()
            if kind == 0:
                ramp_to(0.0)
                hold(rng.uniform(*c.segment_length))
            elif kind in (1, 2):
                rng_k = c.kappa_gentle if kind == 1 else c.kappa_sharp
                ramp_to(sign * rng.uniform(*rng_k))
                # A sharp curve is kept short so its total turn stays below about 120 deg.
                arc_len = rng.uniform(*c.segment_length)
                hold(min(arc_len, 0.66 * math.pi / max(abs(kappa[-1]), 1e-9)))
            else:
                k = rng.uniform(c.kappa_gentle[1], c.kappa_sharp[0] + 0.5 * (c.kappa_sharp[1] - c.kappa_sharp[0]))
                for sgn in (sign, -sign):
                    ramp_to(sgn * k)
                    hold(min(rng.uniform(*c.segment_length), 0.5 * math.pi / k))
        ramp_to(0.0)
        hold(max(c.segment_length[0], 1.0))
        # Trim to the requested length; the last knot's curvature continues beyond it.
        ks, kk = np.asarray(s), np.asarray(kappa)
        if ks[-1] > c.length:
            end_kappa = np.interp(c.length, ks, kk)
            keep = ks < c.length
            ks = np.append(ks[keep], c.length)
            kk = np.append(kk[keep], end_kappa)
        return cls(ks, kk, c.width, c.grid_step)

    def _clearance_points(self, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g = self._grid
        stride = max(1, int(round(step / self.grid_step)))
        return g["s"][::stride], g["x"][::stride], g["y"][::stride]

    def self_clearance(self, separation: float = 40.0, step: float = 1.0) -> float:
        """Smallest distance [m] between two centerline points more than ``separation`` [m]
        of arc length apart (inf for a road shorter than that); centerline sampled every
        ``step`` [m]. All pairs, ``O(N^2)`` in memory: :meth:`clears` answers the threshold
        question without it."""
        s, x, y = self._clearance_points(step)
        dist = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
        far = np.abs(s[:, None] - s[None, :]) > separation
        return float(dist[far].min()) if far.any() else math.inf

    def clears(self, min_clearance: float, separation: float = 40.0, step: float = 1.0) -> bool:
        """``self_clearance(separation, step) >= min_clearance``, decided from the point pairs
        closer than ``min_clearance`` only (a k-d tree query, ``O(N log N)``)."""
        s, x, y = self._clearance_points(step)
        # The tree's radius is padded so that its own rounding cannot drop a pair that the
        # exact distance below (the one self_clearance computes) puts inside the threshold.
        r = min_clearance * (1 + 1e-9) + 1e-9
        pairs = cKDTree(np.stack([x, y], axis=1)).query_pairs(r, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        far = np.abs(s[i] - s[j]) > separation
        return not bool(np.any(np.hypot(x[i[far]] - x[j[far]], y[i[far]] - y[j[far]]) < min_clearance))

    # -- geometry ---------------------------------------------------------------------------

    @property
    def length(self) -> float:
        return float(self.knots_s[-1])

    def _integrate(self) -> dict:
        n = int(math.ceil(self.length / self.grid_step)) + 1
        s = np.linspace(0.0, self.length, n)
        kappa = np.interp(s, self.knots_s, self.knots_kappa)
        ds = np.diff(s)
        # kappa is linear on each grid cell (knots fall on cells at grid_step resolution),
        # so the trapezoid rule integrates phi exactly up to knot placement.
        phi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
        # Each cell as a circular arc: chord ds*sinc(dphi/2) at the mid heading, exact for
        # arcs and straights, so long roads accumulate no drift there.
        dphi = np.diff(phi)
        phi_mid = 0.5 * (phi[1:] + phi[:-1])
        chord = ds * np.sinc(dphi / (2 * np.pi))
        x = np.concatenate([[0.0], np.cumsum(np.cos(phi_mid) * chord)])
        y = np.concatenate([[0.0], np.cumsum(np.sin(phi_mid) * chord)])
        return {"s": s, "kappa": kappa, "phi": phi, "x": x, "y": y,
                "torch": {}}

    def grid(self) -> dict[str, np.ndarray]:
        """The centerline table: arrays ``s, kappa, phi, x, y`` of shape ``(N,)``."""
        return {k: v for k, v in self._grid.items() if k != "torch"}

    def _torch_grid(self, like: Tensor) -> dict[str, Tensor]:
        key = (like.dtype, like.device)
        cache = self._grid["torch"]
        if key not in cache:
            cache[key] = {k: torch.as_tensor(self._grid[k], dtype=like.dtype, device=like.device)
                          for k in ("s", "kappa", "phi", "x", "y")}
            cache[key]["knots_s"] = torch.as_tensor(self.knots_s, dtype=like.dtype, device=like.device)
            cache[key]["knots_kappa"] = torch.as_tensor(self.knots_kappa, dtype=like.dtype, device=like.device)
        return cache[key]

    def kappa(self, s: Tensor) -> Tensor:
        """Curvature [1/m] at arc length ``s`` [m], any shape; torch, differentiable in ``s``."""
        s = torch.as_tensor(s)
        if not s.is_floating_point():
            s = s.to(torch.get_default_dtype())
        g = self._torch_grid(s)
        ks, kk = g["knots_s"], g["knots_kappa"]
        i = torch.clamp(torch.searchsorted(ks, s.detach().contiguous(), right=True) - 1, 0, ks.numel() - 2)
        t = (s - ks[i]) / (ks[i + 1] - ks[i])
        t = torch.clamp(t, 0.0, 1.0)
        return kk[i] + t * (kk[i + 1] - kk[i])

    def kappa_np(self, s) -> np.ndarray:
        """Curvature [1/m] at ``s`` [m], numpy."""
        return np.interp(np.asarray(s, dtype=np.float64), self.knots_s, self.knots_kappa)

    def centerline(self, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Centerline ``(x, y, phi)`` [m, m, rad] at arc length ``s`` [m]; torch, any shape.

        Beyond the ends the road continues as a circular arc of the end curvature.
        """
        s = torch.as_tensor(s)
        if not s.is_floating_point():
            s = s.to(torch.get_default_dtype())
        g = self._torch_grid(s)
        gs = g["s"]
        i = torch.clamp(torch.searchsorted(gs, s.detach().contiguous(), right=True) - 1, 0, gs.numel() - 1)
        t = s - gs[i]
        k0 = g["kappa"][i]
        phi0 = g["phi"][i]
        phi = phi0 + k0 * t
        # Chord of an arc of curvature k0 and length t: heading at its middle, length
        # t*sinc(k0*t/2); exact for arcs and straights, so extrapolation is exact too.
        half = 0.5 * k0 * t
        chord = t * torch.where(half.abs() > 1e-6, torch.sin(half) / torch.where(half == 0, 1.0, half),
                                1.0 - half**2 / 6)
        x = g["x"][i] + chord * torch.cos(phi0 + half)
        y = g["y"][i] + chord * torch.sin(phi0 + half)
        return x, y, phi

    def centerline_np(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`centerline` on NumPy arrays (float64, any shape), no gradients: the
        renderer's per-batch poses, where torch's per-op overhead is most of the cost."""
        s = np.asarray(s, dtype=np.float64)
        return arc_np(s, *self.cells_np(s))

    def cells_np(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """Table rows ``(s_i, kappa_i, phi_i, x_i, y_i)`` of the grid cells holding ``s``."""
        g = self._grid
        gs = g["s"]
        i = np.clip(np.searchsorted(gs, s, side="right") - 1, 0, gs.size - 1)
        return gs[i], g["kappa"][i], g["phi"][i], g["x"][i], g["y"][i]

    def to_world_np(self, s, d, mu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`to_world` on NumPy arrays (float64, broadcasting), no gradients."""
        xc, yc, phi = self.centerline_np(s)
        return xc - d * np.sin(phi), yc + d * np.cos(phi), wrap_angle(phi + np.asarray(mu, dtype=np.float64))

    def to_world(self, s: Tensor, d: Tensor, mu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Curvilinear ``(s, d, mu)`` to world ``(X, Y, psi)``; torch, broadcasting."""
        xc, yc, phi = self.centerline(s)
        return xc - d * torch.sin(phi), yc + d * torch.cos(phi), wrap_angle(phi + mu)

    def to_curvilinear(self, X, Y, psi, s_hint=None, window: float = 30.0):
        """World ``(X, Y, psi)`` to curvilinear ``(s, d, mu)``; numpy arrays of any equal shape.

        The closest centerline point is searched over the whole road, or within
        ``s_hint +- window`` [m] when a hint is given (needed where the road passes near
        itself). Returns numpy arrays ``(s, d, mu)``.
        """
        X, Y, psi = (np.asarray(a, dtype=np.float64) for a in (X, Y, psi))
        shape = np.broadcast(X, Y, psi).shape
        X, Y, psi = (np.array(np.broadcast_to(a, shape)).ravel() for a in (X, Y, psi))
        g = self._grid
        gs, gx, gy = g["s"], g["x"], g["y"]
        out_s = np.empty(X.size)
        hints = None if s_hint is None else np.broadcast_to(np.asarray(s_hint, dtype=np.float64), shape).ravel()
        for j in range(X.size):
            if hints is None:
                lo, hi = 0, gs.size
            else:
                lo = max(0, int(np.searchsorted(gs, hints[j] - window)))
                hi = min(gs.size, int(np.searchsorted(gs, hints[j] + window)) + 1)
            k = lo + int(np.argmin((gx[lo:hi] - X[j]) ** 2 + (gy[lo:hi] - Y[j]) ** 2))
            out_s[j] = gs[k]
        # Newton refinement on the orthogonality condition (p - c(s)) . t(s) = 0.
        s_t = torch.as_tensor(out_s)
        Xt, Yt = torch.as_tensor(X), torch.as_tensor(Y)
        for _ in range(4):
            xc, yc, phi = self.centerline(s_t)
            ex, ey = Xt - xc, Yt - yc
            along = ex * torch.cos(phi) + ey * torch.sin(phi)
            lateral = -ex * torch.sin(phi) + ey * torch.cos(phi)
            kappa = self.kappa(s_t)
            s_t = s_t + along / (1 - kappa * lateral)
        xc, yc, phi = self.centerline(s_t)
        d = -(Xt - xc) * torch.sin(phi) + (Yt - yc) * torch.cos(phi)
        mu = wrap_angle(torch.as_tensor(psi) - phi)
        return tuple(a.numpy().reshape(shape) for a in (s_t, d, mu))


class MultiRoadCurvature:
    """``kappa(s)`` for a batch of cars, car ``b`` on ``roads[b]``: maps ``s (B,)`` to ``(B,)``.

    Differentiable in ``s`` when ``s`` requires gradients; otherwise (a simulator step, four
    calls per RK4 step) each car's lookup is one ``np.interp`` instead of ~10 torch ops.
    """

    def __init__(self, roads: list[Road]) -> None:
        self.roads = roads

    def __call__(self, s: Tensor) -> Tensor:
        if s.shape != (len(self.roads),):
            raise ValueError(f"expected s of shape ({len(self.roads)},), got {tuple(s.shape)}")
        if s.device.type == "cpu" and not (torch.is_grad_enabled() and s.requires_grad):
            k = [np.interp(v, r.knots_s, r.knots_kappa) for r, v in zip(self.roads, s.tolist())]
            return torch.tensor(k, dtype=s.dtype)
        return torch.stack([road.kappa(s[b]) for b, road in enumerate(self.roads)])
