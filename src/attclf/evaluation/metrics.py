"""Metrics of closed-loop episodes (Sec. 5.3, Table 1, Fig. 3 right; Sec. 5.4, Table 2).

Per step ``k = 1..T`` the deviation is ``|d|`` after the k-th control. A step that ends in an
intervention (the car crossed a lane edge, ``|d| > w/2``, and was put back on the centre)
counts as ``|d| = w/2``: the car was at least that far out, and the state after the reset
(``d = 0``) would reward leaving the lane. This reset-and-charge deviation is
``mean_deviation_m``.

The paper's protocol instead ends an episode at its first lane exit: ``*_until_exit`` metrics
use each episode's steps up to and including the first step that left the lane (charged
``w/2`` as above), all steps of an episode that never left it.
"""

from __future__ import annotations

import math

import numpy as np

LAMBDA_MAX = 2.0
NUM_LAMBDA = 101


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
        ``steps_until_exit_mean``, ``smoothness`` (per-episode means), ``episodes`` (rows).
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
    return {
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
