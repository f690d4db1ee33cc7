"""Metrics of closed-loop episodes (Sec. 5.3, Table 1, Fig. 3 right; Sec. 5.4, Table 2).

Per step ``k = 1..T`` the deviation is ``|d|`` after the k-th control. A step that ends in an
intervention (the car crossed a lane edge, ``|d| > w/2``, and was put back on the centre)
counts as ``|d| = w/2``: the car was at least that far out, and the state after the reset
(``d = 0``) would reward leaving the lane. This reset-and-charge deviation is
``mean_deviation_m``.

The paper's protocol instead ends an episode at its first lane exit: ``*_until_exit`` metrics
use each episode's steps up to and including the first step that left the lane (charged
``w/2`` as above), all steps of an episode that never left it.

With obstacles on the road (the ``obstacles`` scenario) a collision ends the episode, and each
record also holds (:func:`obstacle_metrics`): ``collisions`` (0 or 1), ``min_clearance`` (the
smallest distance [m] of the car's footprint to an obstacle box over the episode's steps,
:func:`attclf.sim.obstacles.clearance`; ``None`` for a road without obstacles) and the
deviation *away from obstacles*: the steps whose car centre is more than :data:`AWAY_M` along
``s`` from every obstacle box (``|s - s_o| > half_length + AWAY_M``), and ``obstacles_passed``
(the obstacles whose front end the car's rear has passed by the episode's end: no collision is
easy for a car that stops behind the first obstacle). 15 m is a choice, not a tuned value:
about 2 s at the suite's 8 m/s, the NMPC's prediction horizon, so that ``|d|`` there is meant to
be lane keeping rather than avoidance (docs/obstacles.md).
"""

from __future__ import annotations

import math

import numpy as np

from attclf.clf.barrier import Footprint

LAMBDA_MAX = 2.0
NUM_LAMBDA = 101
#: Distance [m] along the road from every obstacle box beyond which a step counts as away from obstacles.
AWAY_M = 15.0


def lambda_grid(lambda_max: float = LAMBDA_MAX, num: int = NUM_LAMBDA) -> np.ndarray:
    """Thresholds ``lambda`` [m], ``(num,)``, evenly from 0 to ``lambda_max``."""
    return np.linspace(0.0, lambda_max, num)


def deviation_curve(abs_d, lambdas=None) -> np.ndarray:
    """``P(|d| < lambda)`` over all steps, ``(L,)``, for thresholds ``lambdas (L,)`` [m]."""
    abs_d = np.asarray(abs_d, dtype=np.float64).reshape(-1)
    lambdas = lambda_grid() if lambdas is None else np.asarray(lambdas, dtype=np.float64)
    if abs_d.size == 0:
        raise ValueError("deviation_curve needs at least one step")
    if np.any(abs_d < 0) or not np.all(np.isfinite(abs_d)):
        raise ValueError("deviation_curve takes finite |d| >= 0")
    sorted_d = np.sort(abs_d)
    return np.searchsorted(sorted_d, lambdas, side="left") / abs_d.size


def deviation_auc(lambdas, p) -> float:
    """Area under ``P(|d| < lambda)`` divided by the lambda range: in [0, 1], 1 = always on
    the centre line, and equal to ``1 - E[min(|d|, lambda_max)] / lambda_max`` on a fine grid."""
    lambdas, p = np.asarray(lambdas, dtype=np.float64), np.asarray(p, dtype=np.float64)
    span = lambdas[-1] - lambdas[0]
    if lambdas.ndim != 1 or lambdas.size < 2 or not span > 0 or p.shape != lambdas.shape:
        raise ValueError(f"deviation_auc needs increasing lambdas (L >= 2) and p of the same shape, got "
                         f"{lambdas.shape}, {p.shape}")
    return float(np.sum(0.5 * (p[1:] + p[:-1]) * np.diff(lambdas)) / span)


def step_deviation(d_after, intervened, lane_width: float) -> np.ndarray:
    """``|d|`` per step ``(T,)`` from ``d`` after each step and the intervention flags ``(T,)``."""
    d_after, intervened = np.asarray(d_after, dtype=np.float64), np.asarray(intervened, dtype=bool)
    return np.where(intervened, 0.5 * lane_width, np.abs(d_after))


def until_exit(abs_d, first_exit: int | None) -> np.ndarray:
    """The steps ``abs_d[:first_exit + 1]`` of an episode ended at its first lane exit (all if None)."""
    abs_d = np.asarray(abs_d, dtype=np.float64)
    return abs_d if first_exit is None else abs_d[:int(first_exit) + 1]


def obstacle_metrics(abs_d, s_after, truths, clearance, collisions: int, away_m: float = AWAY_M) -> dict:
    """The obstacle fields of one episode's record (module docstring).

    Args:
        abs_d: ``|d|`` per step ``(T,)`` [m] (:func:`step_deviation`).
        s_after: the car's arc length after each step ``(T,)`` [m].
        truths: the road's obstacles ``(K, 4)`` = ``(s_o, d_o, half_length, half_width)`` [m].
        clearance: footprint-to-nearest-obstacle distance after each step ``(T,)`` [m].
        collisions: the episode's collision count.

    Returns:
        ``collisions``, ``min_clearance`` (None without obstacles), ``steps_away``,
        ``mean_abs_d_away`` (None when no step is away) and ``obstacles_passed``.
    """
    abs_d, s_after = np.asarray(abs_d, dtype=np.float64), np.asarray(s_after, dtype=np.float64)
    truths = np.asarray(truths, dtype=np.float64).reshape(-1, 4)
    gap = np.abs(s_after[:, None] - truths[None, :, 0]) - truths[None, :, 2]  # (T, K)
    away = np.all(gap > away_m, axis=1)
    rear = s_after[-1] - Footprint().half_length if len(s_after) else -np.inf
    return {"collisions": int(collisions),
            "min_clearance": float(np.min(clearance)) if len(truths) and len(abs_d) else None,
            "steps_away": int(away.sum()),
            "mean_abs_d_away": float(abs_d[away].mean()) if away.any() else None,
            "obstacles": len(truths), "obstacles_passed": int(np.sum(rear > truths[:, 0] + truths[:, 2]))}


def summarize_obstacles(episodes: list[dict]) -> dict:
    """The obstacle metrics over episode records with :func:`obstacle_metrics` fields:
    ``collisions_per_episode``, ``collision_rate`` (episodes with a collision),
    ``min_clearance_m`` (the smallest over the episodes) and ``mean_min_clearance_m`` (the
    episodes' minima averaged; both None when no road has obstacles),
    ``mean_deviation_away_m`` (``|d|`` over every step away from obstacles; None if none is)
    ``away_steps`` and ``passed_rate`` (obstacles passed of all on the episodes' roads; None
    without any)."""
    collisions = np.array([e["collisions"] for e in episodes], dtype=np.float64)
    clear = np.array([e["min_clearance"] for e in episodes if e["min_clearance"] is not None], dtype=np.float64)
    steps = np.array([e["steps_away"] for e in episodes], dtype=np.float64)
    sums = sum(e["mean_abs_d_away"] * e["steps_away"] for e in episodes if e["steps_away"])
    total = sum(e["obstacles"] for e in episodes)
    return {"collisions_per_episode": float(collisions.mean()), "collision_rate": float(np.mean(collisions > 0)),
            "min_clearance_m": float(clear.min()) if clear.size else None,
            "mean_min_clearance_m": float(clear.mean()) if clear.size else None,
            "mean_deviation_away_m": float(sums / steps.sum()) if steps.sum() else None,
            "away_steps": int(steps.sum()),
            "passed_rate": sum(e["obstacles_passed"] for e in episodes) / total if total else None}


def percentile(values, q: float) -> float:
    values = np.asarray(values, dtype=np.float64)
    return float(np.percentile(values, q)) if values.size else math.nan


def summarize(episodes: list[dict], lambdas=None) -> dict:
    """The metrics of one controller from its episode records.

    Args:
        episodes: records from :func:`attclf.evaluation.runner.run_episode` (``abs_d (T,)``,
            ``step_ms (T,)``, ``interventions``, ``first_exit``, ``smoothness``, ...), in suite order.

    Returns:
        ``mean_deviation_m``, ``interventions_per_episode``, ``off_lane_rate``,
        ``inference_ms_median``, ``inference_ms_p95``, ``deviation_curve {lambda_m, p}``,
        ``deviation_auc``, ``mean_deviation_until_exit_m``, ``deviation_auc_until_exit``,
        ``steps_until_exit_mean``, ``smoothness`` (per-episode means), ``episodes`` (rows);
        with obstacle records also :func:`summarize_obstacles`'s keys, and per row
        ``collisions``, ``min_clearance``, ``mean_abs_d_away`` and ``obstacles_passed``.
    """
    if not episodes:
        raise ValueError("summarize needs at least one episode")
    lambdas = lambda_grid() if lambdas is None else np.asarray(lambdas, dtype=np.float64)
    abs_d = np.concatenate([np.asarray(e["abs_d"], dtype=np.float64) for e in episodes])
    ms = np.concatenate([np.asarray(e["step_ms"], dtype=np.float64) for e in episodes])
    interventions = np.array([e["interventions"] for e in episodes], dtype=np.float64)
    p = deviation_curve(abs_d, lambdas)
    exit_d = [until_exit(e["abs_d"], e["first_exit"]) for e in episodes]
    p_exit = deviation_curve(np.concatenate(exit_d), lambdas)
    smooth_keys = ("mean_abs_du_omega", "mean_abs_du_a", "steering_tv")
    smoothness = {k: float(np.mean([e["smoothness"][k] for e in episodes])) for k in smooth_keys}
    rows = []
    for e, d_exit in zip(episodes, exit_d):
        d = np.asarray(e["abs_d"], dtype=np.float64)
        rows.append({"seed": int(e["seed"]), "mean_abs_d": float(d.mean()), "max_abs_d": float(d.max()),
                     "interventions": int(e["interventions"]), "steps": int(d.size),
                     "mean_abs_d_until_exit": float(d_exit.mean()), "steps_until_exit": int(d_exit.size),
                     "smoothness": {k: float(e["smoothness"][k]) for k in smooth_keys},
                     "scene": e.get("scene", {})})
        if "collisions" in e:
            rows[-1].update({k: e[k] for k in ("collisions", "min_clearance", "mean_abs_d_away", "obstacles_passed")})
    out = {
        "mean_deviation_m": float(abs_d.mean()),
        "interventions_per_episode": float(interventions.mean()),
        "off_lane_rate": float(np.mean(interventions > 0)),
        "inference_ms_median": float(np.median(ms)),
        "inference_ms_p95": percentile(ms, 95),
        "deviation_curve": {"lambda_m": [float(x) for x in lambdas], "p": [float(x) for x in p]},
        "deviation_auc": deviation_auc(lambdas, p),
        "mean_deviation_until_exit_m": float(np.concatenate(exit_d).mean()),
        "deviation_auc_until_exit": deviation_auc(lambdas, p_exit),
        "steps_until_exit_mean": float(np.mean([d.size for d in exit_d])),
        "smoothness": smoothness,
        "episodes": rows,
    }
    if all("collisions" in e for e in episodes):
        out.update(summarize_obstacles(episodes))
    return out
