"""Randomized scenes: lighting, weather, season, road markings, roadside objects, camera effects.

A :class:`Scene` is drawn once per episode from a seed (:func:`draw_scene`) and is fixed
for the episode. It holds

* ``params``: named physical parameters (colours in linear [0, 1] units, angles in rad,
  lengths in m) that the renderer reads, packed into one float32 vector;
* ``objects``: roadside objects (trees, conifers, poles, buildings, fence panels) placed in
  road coordinates and converted to world coordinates, sorted by arc length;
* ``factors``: the categorical choices (time of day, weather, season, centre-line style,
  environment, glare) for ``info`` and for stratifying evaluations.

The lateral layout (metres, left positive, lane centre at 0): the ego lane is ``[-2, 2]``.
A two-lane road has the centre line at ``l = +2`` and the oncoming lane ``[2, 6]``; a
single-lane road is just ``[-2, 2]``. Edge lines sit on the road edges, shoulders and verges
lie beyond. Lane-edge line positions follow ``road.width`` (the ego lane is the whole
``road.width``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from attclf.road import Road
from attclf.sim.roadside import draw_objects
from attclf.sim.roadside import jitter as _jitter

TIMES = ("day", "dusk", "night")
WEATHERS = ("clear", "overcast", "fog", "rain")
SEASONS = ("summer", "autumn", "winter")
CENTER_STYLES = ("solid", "dashed", "double", "faded", "none", "single_lane")
ENVIRONMENTS = ("rural", "forest", "suburban", "open")

# Packed parameter vector: (name, size). The renderer slices it by name.
PARAM_LAYOUT: tuple[tuple[str, int], ...] = (
    ("sun_el", 1), ("sun_az", 1), ("sun_rgb", 3), ("amb_rgb", 3), ("sky_zenith", 3), ("sky_horizon", 3),
    ("sun_disc", 1), ("glare", 1), ("headlights", 1), ("fog_density", 1), ("fog_rgb", 3),
    ("cloud_amp", 1), ("cloud_phase", 2),
    ("asphalt_rgb", 3), ("patch_rgb", 3), ("shoulder_rgb", 3), ("verge_rgb", 3), ("edge_rgb", 3), ("center_rgb", 3),
    ("edge_c", 1), ("edge_e", 1), ("edge_hw", 1), ("edge_alpha", 1),
    ("center_c", 1), ("center_dd", 1), ("center_hw", 1), ("center_alpha", 1),
    ("dash_period", 1), ("dash_duty", 1), ("dash_phase", 1),
    ("shoulder_w", 1), ("tex_asphalt", 1), ("tex_verge", 1), ("tex_phase", 3),
    ("patch_prob", 1), ("patch_seed", 1), ("wet", 1), ("snow", 1),
    ("shadow_strength", 1), ("shadow_period", 1), ("shadow_duty", 1), ("shadow_shear", 1), ("shadow_phase", 1),
    ("exposure", 1), ("noise_std", 1), ("blur", 1), ("vignette", 1), ("noise_seed", 1),
    ("hill_el", 1), ("hill_amp", 1), ("hill_phase", 3), ("hill_rgb", 3),
)
PARAM_SLICES: dict[str, slice] = {}
_o = 0
for _name, _n in PARAM_LAYOUT:
    PARAM_SLICES[_name] = slice(_o, _o + _n)
    _o += _n
PARAM_DIM = _o



@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn.

    Attributes:
        randomize: draw every factor at random; ``False`` gives one fixed clear summer noon
            scene with dashed centre line and no camera effects (tests, debugging).
        p_time: probabilities of day, dusk, night.
        p_weather: probabilities of clear, overcast, fog, rain.
        p_season: probabilities of summer, autumn, winter.
        p_center: probabilities of centre-line styles solid, dashed, double, faded, none,
            single_lane.
        p_environment: probabilities of rural, forest, suburban, open roadsides.
        glare: the sun-glare scenario: low sun ahead of the car in the field of view, snow on
            the roadside, strong bloom (the paper's real-car failure case).
        p_glare: probability of the glare scenario when ``glare`` is off.
        object_density: scale on the number of roadside objects (0 removes them).
        camera_effects: draw exposure, noise, blur and vignetting (off: clean images).
    """

    randomize: bool = True
    p_time: tuple[float, float, float] = (0.6, 0.25, 0.15)
    p_weather: tuple[float, float, float, float] = (0.45, 0.25, 0.15, 0.15)
    p_season: tuple[float, float, float] = (0.45, 0.3, 0.25)
    p_center: tuple[float, float, float, float, float, float] = (0.15, 0.35, 0.15, 0.12, 0.1, 0.13)
    p_environment: tuple[float, float, float, float] = (0.35, 0.25, 0.25, 0.15)
    glare: bool = False
    p_glare: float = 0.0
    object_density: float = 1.0
    camera_effects: bool = True

    def __post_init__(self) -> None:
        for name, n in (("p_time", 3), ("p_weather", 4), ("p_season", 3), ("p_center", 6), ("p_environment", 4)):
            p = getattr(self, name)
            if len(p) != n or min(p) < 0 or not sum(p) > 0:
                raise ValueError(f"SceneConfig.{name} must be {n} non-negative weights with a positive sum, got {p!r}")
        if not 0.0 <= self.p_glare <= 1.0:
            raise ValueError(f"SceneConfig.p_glare must be in [0, 1], got {self.p_glare!r}")
        if not (math.isfinite(self.object_density) and self.object_density >= 0):
            raise ValueError(f"SceneConfig.object_density must be >= 0, got {self.object_density!r}")


@dataclass(eq=False)
class Scene:
    """One drawn scene.

    Attributes:
        seed: the seed it was drawn from.
        factors: categorical choices, e.g. ``{"time": "dusk", "weather": "fog", ...}``.
        values: every parameter by name (floats or tuples), for ``info``.
        params: packed parameters ``(PARAM_DIM,)`` float32.
        objects: roadside objects ``(N, OBJ_DIM)`` float32 sorted by ``s``
            (:mod:`attclf.sim.roadside`).
    """

    seed: int
    factors: dict
    values: dict
    params: torch.Tensor
    objects: torch.Tensor
    objects_np: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # The renderer slices a window of objects per frame; NumPy slicing is far cheaper
        # than small torch ops.
        self.objects_np = self.objects.numpy()

    def describe(self) -> dict:
        """Factors and parameters as plain Python values (for ``info`` and logs)."""
        return {"seed": self.seed, **self.factors, **self.values, "n_objects": int(self.objects.shape[0])}

    def without_lines(self) -> Scene:
        """This scene with neither edge nor centre lines (``edge_alpha = center_alpha = 0``),
        everything else as drawn: a two-lane road keeps both lanes (the ego lane ``[-2, 2]`` m of
        the road's ``[-2, 6]`` m), and its ``center_line`` factor reads ``none``."""
        values = {**self.values, "edge_alpha": 0.0, "center_alpha": 0.0}
        params = self.params.clone()
        for name in ("edge_alpha", "center_alpha"):
            params[PARAM_SLICES[name]] = 0.0
        factors = dict(self.factors)
        if factors.get("center_line") != "single_lane":
            factors["center_line"] = "none"
        return Scene(seed=self.seed, factors=factors, values=values, params=params, objects=self.objects)


def _choice(rng: np.random.Generator, names, p):
    p = np.asarray(p, dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def draw_scene(seed: int, road: Road, config: SceneConfig = SceneConfig(), heading: float = 0.0) -> Scene:
    """Draw a scene for ``road``.

    Args:
        seed: any integer; the same seed, road and config give the same scene.
        road: the road the objects are placed along.
        config: factor probabilities and scenario switches.
        heading: world heading [rad] of the road where the episode starts; the glare scenario
            puts the sun ahead of it.
    """
    rng = np.random.default_rng(seed)
    c = config
    time_, weather, season, center, environment, glare = _draw_factors(rng, c)
    u: _Uniform = rng.uniform if c.randomize else _midpoint
    # The stages draw from ``rng`` in this order; a scene depends on it.
    v: dict[str, Any] = {}
    _light_and_sky(v, rng, u, time_, weather, glare, heading)
    _ground(v, rng, u, season, glare, c.randomize)
    _markings(v, rng, u, road, center, c.randomize)
    _shadows_and_camera(v, rng, u, time_, weather, season, environment, c.randomize, c.camera_effects)

    packed = np.zeros(PARAM_DIM, dtype=np.float32)
    for name, n in PARAM_LAYOUT:
        packed[PARAM_SLICES[name]] = np.asarray(v[name], dtype=np.float32).reshape(n)
    params = torch.from_numpy(packed)
    objects = draw_objects(rng, road, environment, season, v, c.object_density, c.randomize)
    factors = {"time": time_, "weather": weather, "season": season, "center_line": center,
               "environment": environment, "glare": glare}
    values = {k: (tuple(float(y) for y in x) if isinstance(x, (tuple, list, np.ndarray)) else float(x)) for k, x in v.items()}
    return Scene(seed=int(seed), factors=factors, values=values, params=params, objects=objects)


_Uniform = Callable[[float, float], float]


def _midpoint(lo: float, hi: float) -> float:
    """The fixed scene's stand-in for a uniform draw."""
    return 0.5 * (lo + hi)


def _draw_factors(rng: np.random.Generator, c: SceneConfig) -> tuple[str, str, str, str, str, bool]:
    """The scene's factors ``(time, weather, season, centre line, environment, glare)``."""
    if c.randomize:
        time_ = _choice(rng, TIMES, c.p_time)
        weather = _choice(rng, WEATHERS, c.p_weather)
        season = _choice(rng, SEASONS, c.p_season)
        center = _choice(rng, CENTER_STYLES, c.p_center)
        environment = _choice(rng, ENVIRONMENTS, c.p_environment)
        glare = c.glare or bool(rng.uniform() < c.p_glare)
    else:
        time_, weather, season, center, environment, glare = "day", "clear", "summer", "dashed", "rural", c.glare
    if glare:
        # The paper's failure case: low winter sun straight ahead, snow on the roadside.
        time_, weather, season = "day", "clear", "winter"
    return time_, weather, season, center, environment, glare


def _light_and_sky(v: dict[str, Any], rng: np.random.Generator, u: _Uniform, time_: str, weather: str,
                   glare: bool, heading: float) -> None:
    """Sun, ambient light, sky, clouds, fog and wetness into ``v``."""
    if time_ == "day":
        v["sun_el"] = u(0.03, 0.12) if glare else u(0.35, 1.2)
        v["sun_rgb"] = (1.0, 0.96, 0.88)
        v["amb_rgb"] = (0.42, 0.46, 0.52)
        v["sky_zenith"] = _jitter(rng, (0.22, 0.42, 0.85), 0.15)
        v["sky_horizon"] = _jitter(rng, (0.70, 0.80, 0.92), 0.08)
        v["headlights"] = 0.0
    elif time_ == "dusk":
        v["sun_el"] = u(0.0, 0.12)
        v["sun_rgb"] = _jitter(rng, (1.0, 0.55, 0.28), 0.15)
        v["amb_rgb"] = (0.22, 0.22, 0.32)
        v["sky_zenith"] = _jitter(rng, (0.12, 0.16, 0.38), 0.2)
        v["sky_horizon"] = _jitter(rng, (0.95, 0.55, 0.35), 0.15)
        v["headlights"] = u(0.0, 0.6)
    else:
        v["sun_el"] = u(-0.6, -0.2)
        v["sun_rgb"] = (0.0, 0.0, 0.0)
        v["amb_rgb"] = _jitter(rng, (0.03, 0.035, 0.05), 0.3)
        v["sky_zenith"] = (0.01, 0.012, 0.03)
        v["sky_horizon"] = _jitter(rng, (0.05, 0.05, 0.08), 0.4)
        v["headlights"] = u(0.8, 1.3)
    v["sun_az"] = heading + (u(-0.35, 0.35) if glare else u(-math.pi, math.pi))
    v["sun_disc"] = 1.0 if time_ != "night" else 0.0
    v["glare"] = u(1.2, 2.2) if glare else 0.0
    v["cloud_amp"] = u(0.0, 0.12)
    v["cloud_phase"] = (u(0, 6.3), u(0, 6.3))
    v["fog_density"] = 0.0
    v["wet"] = u(0.0, 0.5) if rng.uniform() < 0.2 else 0.0
    if weather in ("overcast", "fog", "rain"):
        grey = u(0.55, 0.8) * (0.15 if time_ == "night" else (0.5 if time_ == "dusk" else 1.0))
        v["sky_zenith"] = (grey * 0.92, grey * 0.95, grey)
        v["sky_horizon"] = (grey * 1.05, grey * 1.06, grey * 1.08)
        v["amb_rgb"] = tuple(a + 0.6 * grey * 0.5 for a in v["amb_rgb"])
        v["sun_rgb"] = tuple(0.12 * s for s in v["sun_rgb"])
        v["sun_disc"] = 0.0
        v["cloud_amp"] = u(0.0, 0.05)
    if weather == "fog":
        v["fog_density"] = u(0.015, 0.06)
    if weather == "rain":
        v["wet"] = u(0.6, 1.0)
    v["fog_rgb"] = v["sky_horizon"]


def _ground(v: dict[str, Any], rng: np.random.Generator, u: _Uniform, season: str, glare: bool,
            randomize: bool) -> None:
    """Asphalt, patches, snow, verge, shoulder and texture into ``v``."""
    grey = u(0.16, 0.36)
    tint = u(-0.03, 0.03)
    wet_dark = 1 - 0.45 * v["wet"]
    v["asphalt_rgb"] = tuple(wet_dark * x for x in (grey + tint, grey, grey - tint))
    patch_gain = u(0.6, 1.4)
    v["patch_rgb"] = tuple(x * patch_gain for x in v["asphalt_rgb"])
    v["patch_prob"] = u(0.0, 0.45) if rng.uniform() < 0.6 else 0.0
    v["patch_seed"] = u(0.0, 100.0)
    v["snow"] = u(0.6, 1.0) if (season == "winter" and (glare or rng.uniform() < 0.6)) else 0.0
    verge = {"summer": (0.20, 0.36, 0.10), "autumn": (0.40, 0.33, 0.14), "winter": (0.30, 0.28, 0.22)}[season]
    verge = _jitter(rng, verge, 0.2)
    if v["snow"] > 0:
        verge = tuple((1 - v["snow"]) * a + v["snow"] * b for a, b in zip(verge, (0.92, 0.94, 0.97)))
    v["verge_rgb"] = verge
    shoulder_kind = rng.integers(3) if randomize else 1
    v["shoulder_rgb"] = [(0.45, 0.42, 0.37), v["asphalt_rgb"], tuple(0.7 * x + 0.1 for x in verge)][shoulder_kind]
    if v["snow"] > 0.8:
        v["shoulder_rgb"] = tuple(0.5 * a + 0.5 * b for a, b in zip(v["shoulder_rgb"], verge))
    v["shoulder_w"] = u(0.3, 2.0)
    v["tex_asphalt"] = u(0.04, 0.14)
    v["tex_verge"] = u(0.1, 0.35)
    v["tex_phase"] = (u(0, 6.3), u(0, 6.3), u(0, 6.3))


def _markings(v: dict[str, Any], rng: np.random.Generator, u: _Uniform, road: Road, center: str,
              randomize: bool) -> None:
    """Edge and centre lines (colour, width, offsets, dashes) into ``v``."""
    half = 0.5 * road.width
    white = _jitter(rng, (0.88, 0.88, 0.85), 0.05)
    yellow = _jitter(rng, (0.85, 0.65, 0.12), 0.1)
    v["edge_rgb"] = white
    v["center_rgb"] = yellow if (rng.uniform() < 0.6 or not randomize) else white
    v["edge_hw"] = u(0.05, 0.1)
    v["edge_alpha"] = (u(0.35, 1.0) if rng.uniform() < 0.85 else 0.0) if randomize else 1.0
    if center == "single_lane":
        v["edge_c"], v["edge_e"] = 0.0, half
    else:
        v["edge_c"], v["edge_e"] = half, 2 * half
    v["center_c"] = half
    v["center_dd"] = u(0.1, 0.15) if center == "double" else 0.0
    v["center_hw"] = u(0.05, 0.09)
    v["center_alpha"] = {"solid": 1.0, "dashed": 1.0, "double": 1.0, "faded": u(0.15, 0.45),
                         "none": 0.0, "single_lane": 0.0}[center]
    dashed = center == "dashed" or (center == "faded" and rng.uniform() < 0.5)
    v["dash_period"] = u(8.0, 14.0)
    v["dash_duty"] = u(0.25, 0.45) if dashed else 1.0
    v["dash_phase"] = u(0.0, 1.0)


def _shadows_and_camera(v: dict[str, Any], rng: np.random.Generator, u: _Uniform, time_: str, weather: str,
                        season: str, environment: str, randomize: bool, camera_effects: bool) -> None:
    """Tree shadows, exposure, noise, blur, vignetting and the distant hills into ``v``."""
    sunny = weather == "clear" and time_ != "night"
    v["shadow_strength"] = u(0.4, 0.8) if (sunny and (rng.uniform() < 0.6 or not randomize)) else 0.0
    v["shadow_period"] = u(6.0, 25.0)
    v["shadow_duty"] = u(0.15, 0.5)
    v["shadow_shear"] = u(-1.5, 1.5)
    v["shadow_phase"] = u(0.0, 1.0)
    fx = camera_effects and randomize
    v["exposure"] = (u(0.75, 1.35) if fx else 1.0) * (1.6 if time_ == "night" else 1.0)
    v["noise_std"] = u(0.0, 0.03) if fx else 0.0
    v["blur"] = (u(0.2, 1.0) if rng.uniform() < 0.35 else 0.0) if fx else 0.0
    v["vignette"] = u(0.0, 0.35) if fx else 0.0
    v["noise_seed"] = float(rng.integers(0, 997))
    v["hill_el"] = u(-0.01, 0.04)
    v["hill_amp"] = u(0.0, 0.06) if environment != "forest" else u(0.02, 0.05)
    v["hill_phase"] = (u(0, 6.3), u(0, 6.3), u(0, 6.3))
    hill = _jitter(rng, (0.30, 0.38, 0.30) if season != "winter" else (0.7, 0.72, 0.76), 0.15)
    # Distant hills take on the sky's haze colour.
    v["hill_rgb"] = tuple(0.55 * a + 0.45 * b for a, b in zip(hill, v["sky_horizon"]))
    if time_ == "night":
        v["hill_rgb"] = tuple(0.5 * x for x in v["sky_horizon"])
