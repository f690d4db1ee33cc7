"""The RMSE of a perception estimator over roads, with its interval over roads and training
seeds (the per-road errors come from :func:`attclf.training.perception_scores.road_errors`).

A test split holds few roads (the demo data's 14) and the error is mostly a per-road bias
(docs/policies.md), so a road or two more or fewer without edge lines (15 % of the roads, read
about twice as coarse) move the RMSE over all roads by a centimetre: the point estimate is
given with the interval that says how far to trust it, and few roads need a dataset of their own
(``scripts/perception_heldout.py``).
"""

from __future__ import annotations

import math

import numpy as np

from attclf.report.stats import Arm, Interval, mean_interval
from attclf.state import ESTIMATE
from attclf.training.perception_scores import RoadErrors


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
    if not errors:
        raise ValueError("rmse_interval needs the road errors of at least one estimator")
    if any(not np.array_equal(e.road, errors[0].road) for e in errors):
        raise ValueError("rmse_interval needs every estimator scored on the same roads")
    j = ESTIMATE.names.index(target)
    X = np.stack([e.mse[:, j] for e in errors])
    iv = mean_interval(Arm(X, seeds=tuple(range(len(errors))), trained=len(errors) > 1), level=level)
    rmse = math.sqrt(iv.mean)
    root = lambda x: math.sqrt(max(x, 0.0))  # noqa: E731
    se = iv.se / (2 * rmse) if rmse > 0 else 0.0
    return Interval(rmse, root(iv.lo), root(iv.hi), iv.seeds, iv.episodes, se, iv.df)
