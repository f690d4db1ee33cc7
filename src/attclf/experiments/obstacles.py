"""The stages of ``attclf reproduce --preset obstacles`` after the training (docs/presets.md).

The preset is the demo's pipeline on obstacle roads: obstacle expert data (``GenerateConfig(obstacles=True)``:
the avoiding NMPC labels the frames), the obstacle policies
(:data:`~attclf.experiments.config.OBSTACLE_PRESET_KINDS`, every seed) trained on it, then

1. ``eval-obstacles``: nmpc, clf, cbf-clf and the learned rows on the obstacle suite
   (``results_obstacles.json``; :func:`attclf.experiments.reproduce.stage_evaluate`);
2. ``obstacle-reference``: :data:`REFERENCE_METHODS` on the same episodes without obstacles
   (``obstacle_reference.json``, :func:`~attclf.experiments.obstacle_tracks.reference_results`),
   the lane-keeping reference of the claim "the barrier costs little lane keeping";
3. ``obstacle-tracks``: every method's first seed driven again on :func:`figure_seeds`
   (``obstacle_tracks.json``, :func:`~attclf.experiments.obstacle_tracks.episode_tracks`), the
   top-view figure's data;

and the report (:mod:`attclf.report.obstacles`, :mod:`attclf.report.obstacle_figure`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from typing import Any

from attclf import atomic
from attclf.experiments.config import OBSTACLE_METHODS, ReproduceConfig
from attclf.experiments.obstacle_tracks import episode_tracks, reference_results, with_slots
from attclf.experiments.plan import controller_specs, suite_config
from attclf.report.run_folder import OBSTACLE_REFERENCE, OBSTACLE_TRACKS, RESULTS_OBSTACLES

__all__ = ["REFERENCE_METHODS", "figure_seeds", "stage_obstacle_reference", "stage_obstacle_tracks"]

#: Lane keeping alone, the reference of "the barrier costs little lane keeping".
REFERENCE_METHODS = ("clf",)
#: Episodes the top-view figure shows at most.
FIGURE_EPISODES = 2
# Lane keeping alone hits most obstacles; a collision of a controller meant to avoid them is
# what the figure should show.
_NOT_AVOIDING = ("clf",)


def figure_seeds(results: dict[str, Any] | None, seeds: list[int]) -> list[int]:
    """The episodes of the figure: the suite's first, then the first in which a controller meant
    to avoid obstacles (all but lane keeping alone, any training seed) collided, if any."""
    out = seeds[:1]
    hit = sorted({int(ep["seed"]) for name, c in ((results or {}).get("controllers") or {}).items()
                  if name.split("@")[0] not in _NOT_AVOIDING and isinstance(c, dict)
                  for ep in c.get("episodes") or [] if isinstance(ep, dict) and ep.get("collisions")})
    out += [s for s in hit if s not in out][:FIGURE_EPISODES - len(out)]
    return out


def stage_obstacle_reference(cfg: ReproduceConfig) -> dict:
    suite = suite_config(cfg, "obstacles")
    ref = reference_results(with_slots(controller_specs(cfg, REFERENCE_METHODS), replace(suite, scenario="normal")),
                            suite)
    atomic.write_json(cfg.run_dir / OBSTACLE_REFERENCE, ref, indent=1)
    return {name: c["mean_deviation_away_m"] for name, c in ref["controllers"].items()}


def stage_obstacle_tracks(cfg: ReproduceConfig) -> dict:
    suite = suite_config(cfg, "obstacles")
    path = cfg.run_dir / RESULTS_OBSTACLES
    results = json.loads(path.read_text()) if path.is_file() else None
    seeds = figure_seeds(results, suite.seeds)
    specs = with_slots(controller_specs(replace(cfg, seeds=1), OBSTACLE_METHODS), suite)
    atomic.write_json(cfg.run_dir / OBSTACLE_TRACKS, episode_tracks(specs, suite, seeds), indent=1)
    return {"seeds": seeds, "controllers": len(specs)}
