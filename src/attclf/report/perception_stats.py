"""The RMSE of a perception estimator over roads, with its interval over roads and training
seeds, and the ratio of two estimators' RMSEs on the same roads with its interval (the per-road
errors come from :func:`attclf.training.perception_scores.road_errors`).

A test split holds few roads (the demo data's 14) and the error is mostly a per-road bias
(docs/policies.md), so a road or two more or fewer without edge lines (15 % of the roads, read
about twice as coarse) move the RMSE over all roads by a centimetre: the point estimate is
given with the interval that says how far to trust it, and few roads need a dataset of their own
(``scripts/perception_heldout.py``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from attclf.report.stats import Arm, Interval, mean_interval, ratio_interval
from attclf.state import ESTIMATE
from attclf.training.perception_scores import RoadErrors


def _mse_arm(errors: list[RoadErrors], target: str) -> Arm:
    """The per-road MSE of ``target`` as an :class:`~attclf.report.stats.Arm` ``(estimators, roads)``."""
    if not errors:
        raise ValueError("a perception interval needs the road errors of at least one estimator")
    if any(not np.array_equal(e.road, errors[0].road) for e in errors):
        raise ValueError("a perception interval needs every estimator scored on the same roads")
    j = ESTIMATE.names.index(target)
    return Arm(np.stack([e.mse[:, j] for e in errors]), seeds=tuple(range(len(errors))), trained=len(errors) > 1)


def rmse_interval(errors: list[RoadErrors], target: str = "d", level: float = 0.95) -> Interval:
    """The RMSE of ``target`` over the roads of ``errors`` (one entry per estimator, each a
    training seed of one method, all on the same roads) with its ``level`` interval.

    The statistic is ``sqrt(mean over estimators and roads of a road's MSE)``, the RMSE over all
    frames when every road has as many scored frames. Its interval is the interval of the mean
    MSE over the estimators (seed level) and the roads (episode level, paired across
    estimators) of :func:`attclf.report.stats.mean_interval`, its ends put through the square
    root (a monotone map keeps the coverage); one estimator gives the interval over roads alone.
    ``se`` is the RMSE's delta-method standard error, ``se(MSE) / (2 RMSE)``. Raises
    ``ValueError`` when the estimators were scored on different roads."""
    iv = mean_interval(_mse_arm(errors, target), level=level)
    rmse = math.sqrt(iv.mean)
    root = lambda x: math.sqrt(max(x, 0.0))  # noqa: E731
    se = iv.se / (2 * rmse) if rmse > 0 else 0.0
    return Interval(rmse, root(iv.lo), root(iv.hi), iv.seeds, iv.episodes, se, iv.df)


def rmse_ratio_interval(a: list[RoadErrors], b: list[RoadErrors], target: str = "d", level: float = 0.95
                        ) -> Interval:
    """``RMSE(a) / RMSE(b)`` of ``target`` for two methods (each a list of estimators, one per
    training seed) scored on the same roads, with its ``level`` interval.

    The ratio of RMSEs is the square root of the ratio of mean MSEs: the interval is
    :func:`attclf.report.stats.ratio_interval`'s for the MSEs (roads paired across the methods,
    seeds resampled independently: a variant and its base at one seed index are two trainings),
    ratio and ends through the square root; ``se`` (on the log scale, as for any ratio) is
    halved. Below 1 where ``a`` reads finer. Raises ``ValueError`` when the estimators were
    scored on different roads."""
    x, y = _mse_arm(a, target), _mse_arm(b, target)
    if not np.array_equal(a[0].road, b[0].road):
        raise ValueError("a perception interval needs every estimator scored on the same roads")
    iv = ratio_interval(x, y, level=level)
    return replace(iv, mean=math.sqrt(iv.mean), lo=math.sqrt(iv.lo), hi=math.sqrt(iv.hi), se=iv.se / 2)
