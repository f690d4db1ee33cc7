"""The RMSE of a perception estimator with its interval (attclf.report.perception_stats)."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.report.perception_stats import rmse_interval, rmse_ratio_interval
from attclf.training.perception_scores import RoadErrors


def errors(mse_d: np.ndarray, roads: np.ndarray | None = None) -> RoadErrors:
    r = len(mse_d)
    roads = np.arange(r) if roads is None else roads
    return RoadErrors(roads, np.column_stack([mse_d, mse_d / 100, mse_d / 1e4]), np.full(r, 96), np.ones(r, bool),
                      np.ones(r, bool), np.zeros((r, 3)))


def test_the_point_is_the_rmse_over_roads_and_seeds_and_a_constant_error_has_no_spread():
    iv = rmse_interval([errors(np.array([0.01, 0.03])), errors(np.array([0.02, 0.04]))])
    assert iv.mean == pytest.approx(np.sqrt(0.025)) and iv.seeds == 2 and iv.episodes == 2
    flat = rmse_interval([errors(np.full(5, 0.0025))] * 3)
    assert (flat.lo, flat.mean, flat.hi) == pytest.approx((0.05, 0.05, 0.05))
    assert rmse_interval([errors(np.full(5, 0.0025))], "mu").mean == pytest.approx(0.005)


def test_one_bad_road_among_few_widens_the_interval_and_it_covers_the_population_rmse():
    rng = np.random.default_rng(0)
    # Roads' MSE: most near 0.04^2, one in 25 a road read at 0.17 m (as a road without lines).
    def draw(n: int) -> np.ndarray:
        return np.where(rng.uniform(size=n) < 0.04, 0.17**2, rng.gamma(4.0, 0.04**2 / 4.0, size=n))
    truth = np.sqrt(0.96 * 0.04**2 + 0.04 * 0.17**2)
    few, many = rmse_interval([errors(draw(14))]), rmse_interval([errors(draw(300))])
    assert many.hi - many.lo < few.hi - few.lo
    covered = [iv.lo <= truth <= iv.hi for iv in (rmse_interval([errors(draw(60))]) for _ in range(200))]
    assert np.mean(covered) >= 0.85


def test_estimators_on_different_roads_are_an_error():
    with pytest.raises(ValueError, match="same roads"):
        rmse_interval([errors(np.ones(3)), errors(np.ones(3), roads=np.array([0, 1, 5]))])
    with pytest.raises(ValueError, match="at least one"):
        rmse_interval([])


def test_the_rmse_ratio_is_the_root_of_the_mse_ratio_and_resolves_a_clearly_finer_method():
    rng = np.random.default_rng(1)
    base = [errors(rng.gamma(4.0, 0.06**2 / 4.0, size=200)) for _ in range(3)]
    half = [errors(e.mse[:, 0] / 4 * rng.uniform(0.8, 1.2, size=200)) for e in base]  # half the RMSE
    iv = rmse_ratio_interval(half, base)
    assert iv.mean == pytest.approx(np.sqrt(np.mean([e.mse[:, 0] for e in half]) / np.mean([e.mse[:, 0] for e in base])))
    assert 0.4 < iv.lo < iv.mean < iv.hi < 0.6 and iv.log and iv.p_value(1.0) < 0.05
    same = rmse_ratio_interval(base, base)
    assert same.mean == pytest.approx(1.0) and same.lo < 1.0 < same.hi
    with pytest.raises(ValueError, match="same roads"):
        rmse_ratio_interval([errors(np.ones(3))], [errors(np.ones(3), roads=np.array([0, 1, 5]))])
