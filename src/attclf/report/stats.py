"""Paired bootstrap intervals over episodes and training seeds, and the three-way verdict.

A method's numbers are a matrix ``X (S, E)``: one row per training seed (its controllers ``m``,
``m@1``, ... in results.json; one row for a method without training), one column per held-out
episode. Two methods are compared on the episodes both ran (paired: every method drives the
same episode seeds). The bootstrap resamples the episodes jointly for both methods (the pairing)
and each method's seeds independently (separate trainings), ``n_boot`` times, and takes the
percentile interval of the statistic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from attclf.methods import split_seed

Verdict = Literal["holds", "does not hold", "inconclusive"]
N_BOOT = 4000
LEVEL = 0.95
SEED = 0  # the bootstrap's own seed: a report is the same every time it is written


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap interval.

    Attributes:
        mean: the statistic on the data.
        lo, hi: the ``LEVEL`` percentile interval.
        seeds: training seeds behind it (the larger of the two methods' for a difference).
        episodes: episodes behind it (paired ones for a difference).
    """

    mean: float
    lo: float
    hi: float
    seeds: int
    episodes: int

    def text(self, digits: int = 3) -> str:
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def _value(ep: dict[str, Any], key: str) -> float | None:
    v = ep.get(key) if "." not in key else (ep.get(key.split(".")[0]) or {}).get(key.split(".")[1])
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def seed_variants(controllers: dict[str, dict[str, Any]], name: str) -> list[dict[str, Any]]:
    """The controllers of method ``name`` for every training seed (``name``, ``name@1``, ...)."""
    found = sorted(((split_seed(n)[1], c) for n, c in controllers.items() if split_seed(n)[0] == name),
                   key=lambda t: t[0])
    return [c for _, c in found if isinstance(c, dict)]


def episode_values(controllers: dict[str, dict[str, Any]], name: str, key: str) -> list[dict[int, float]]:
    """Per training seed of method ``name``: ``{episode seed: value of key}`` (``key`` an episode
    field, e.g. ``mean_abs_d``, or ``smoothness.steering_tv``)."""
    out = []
    for c in seed_variants(controllers, name):
        row = {int(ep["seed"]): v for ep in c.get("episodes") or []
               if isinstance(ep, dict) and "seed" in ep and (v := _value(ep, key)) is not None}
        if row:
            out.append(row)
    return out


def paired_matrices(a: list[dict[int, float]], b: list[dict[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """``(A (S_a, E), B (S_b, E))`` on the E episodes every seed of both methods ran."""
    common = sorted(set.intersection(*(set(r) for r in a + b))) if a and b else []
    return (np.array([[r[e] for e in common] for r in a], dtype=np.float64).reshape(len(a), len(common)),
            np.array([[r[e] for e in common] for r in b], dtype=np.float64).reshape(len(b), len(common)))


def _resampled_means(X: np.ndarray, eps: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(n_boot,)`` means of X over resampled seeds and the given resampled episodes ``eps (n_boot, E)``."""
    seeds = rng.integers(0, X.shape[0], size=(eps.shape[0], X.shape[0]))
    return X[seeds[:, :, None], eps[:, None, :]].mean(axis=(1, 2))


def bootstrap_mean(X: np.ndarray, n_boot: int = N_BOOT, level: float = LEVEL, seed: int = SEED) -> Interval:
    """The mean of ``X (S, E)`` over seeds and episodes with its bootstrap interval."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.size == 0:
        raise ValueError(f"bootstrap_mean needs a non-empty (seeds, episodes) matrix, got shape {X.shape}")
    rng = np.random.default_rng(seed)
    eps = rng.integers(0, X.shape[1], size=(n_boot, X.shape[1]))
    stats = _resampled_means(X, eps, rng)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(X.mean()), float(lo), float(hi), X.shape[0], X.shape[1])


def bootstrap_difference(A: np.ndarray, B: np.ndarray, scale: float = 1.0, n_boot: int = N_BOOT,
                         level: float = LEVEL, seed: int = SEED) -> Interval:
    """``mean(A) - scale * mean(B)`` for paired ``A (S_a, E)``, ``B (S_b, E)`` (same columns =
    same episodes) with its paired bootstrap interval. ``scale`` turns a ratio claim
    ``mean(A) / mean(B) <= r`` into the sign of ``mean(A) - r mean(B)``."""
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    if A.ndim != 2 or B.ndim != 2 or A.shape[1] != B.shape[1] or A.size == 0 or B.size == 0:
        raise ValueError(f"bootstrap_difference needs paired (seeds, episodes) matrices, got {A.shape}, {B.shape}")
    rng = np.random.default_rng(seed)
    eps = rng.integers(0, A.shape[1], size=(n_boot, A.shape[1]))
    stats = _resampled_means(A, eps, rng) - scale * _resampled_means(B, eps, rng)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(A.mean() - scale * B.mean()), float(lo), float(hi), max(A.shape[0], B.shape[0]),
                    A.shape[1])


def verdict(diff: Interval) -> Verdict:
    """For a claim "the difference is negative": ``holds`` when the whole interval is below 0,
    ``does not hold`` when it is all above 0, ``inconclusive`` when it contains 0."""
    if diff.hi < 0:
        return "holds"
    if diff.lo > 0:
        return "does not hold"
    return "inconclusive"


def combine(verdicts: list[Verdict]) -> Verdict:
    """A claim made of parts (an order ``a < b < c``): holds when every part holds, does not hold
    when any part does not, inconclusive otherwise."""
    if any(v == "does not hold" for v in verdicts):
        return "does not hold"
    return "holds" if verdicts and all(v == "holds" for v in verdicts) else "inconclusive"
