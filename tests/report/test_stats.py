"""Bootstrap intervals and verdicts on constructed data where the answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.report.stats import (
    Interval,
    bootstrap_difference,
    bootstrap_mean,
    combine,
    episode_values,
    paired_matrices,
    verdict,
)


def test_interval_of_a_mean_covers_the_truth_about_95_percent():
    rng = np.random.default_rng(1)
    trials, covered = 200, 0
    for t in range(trials):
        X = rng.normal(0.3, 0.1, size=(1, 40))
        ci = bootstrap_mean(X, n_boot=1000, seed=t)
        assert ci.lo <= ci.mean <= ci.hi and ci.seeds == 1 and ci.episodes == 40
        covered += ci.lo <= 0.3 <= ci.hi
    # Percentile intervals of n = 40 run a little narrow; 95 % nominal, binomial sd ~1.5 %.
    assert 0.88 <= covered / trials <= 0.99


def test_pairing_separates_what_two_point_estimates_cannot():
    """Hard and easy episodes dominate the spread; the paired difference still sees a 0.05 m gain."""
    rng = np.random.default_rng(2)
    episode = rng.uniform(0.1, 1.0, size=30)
    A = (episode - 0.05 + rng.normal(0, 0.01, 30))[None]
    B = (episode + rng.normal(0, 0.01, 30))[None]
    a, b = bootstrap_mean(A), bootstrap_mean(B)
    assert a.hi > b.lo  # the two intervals overlap ...
    d = bootstrap_difference(A, B)
    assert d.hi < 0 and verdict(d) == "holds"  # ... the paired one does not
    assert d.mean == pytest.approx(A.mean() - B.mean())
    assert verdict(bootstrap_difference(B, A)) == "does not hold"


def test_seed_spread_widens_the_interval_and_can_make_it_inconclusive():
    rng = np.random.default_rng(3)
    episodes = rng.uniform(0.1, 0.5, size=50)
    B = episodes[None]
    one_seed = (episodes - 0.03)[None]
    three_seeds = np.stack([episodes - 0.03 + s for s in (-0.2, 0.0, 0.2)])  # same mean, seeds far apart
    tight, wide = bootstrap_difference(one_seed, B), bootstrap_difference(three_seeds, B)
    assert tight.mean == pytest.approx(wide.mean) and wide.seeds == 3
    assert verdict(tight) == "holds" and verdict(wide) == "inconclusive"
    assert (wide.hi - wide.lo) > 5 * (tight.hi - tight.lo)


def test_scaled_difference_decides_a_ratio_claim():
    B = np.full((1, 20), 0.4) + np.linspace(-0.01, 0.01, 20)
    A = 0.5 * B  # ratio 0.5 on every episode
    assert verdict(bootstrap_difference(A, B, scale=0.57)) == "holds"
    assert verdict(bootstrap_difference(A, B, scale=0.4)) == "does not hold"


def test_three_way_verdict_and_combination():
    assert verdict(Interval(-0.2, -0.3, -0.1, 1, 10)) == "holds"
    assert verdict(Interval(0.2, 0.1, 0.3, 1, 10)) == "does not hold"
    assert verdict(Interval(0.0, -0.1, 0.1, 1, 10)) == "inconclusive"
    assert verdict(Interval(-0.1, -0.2, 0.0, 1, 10)) == "inconclusive"  # touching 0 is not below it
    assert combine(["holds", "holds"]) == "holds"
    assert combine(["holds", "inconclusive"]) == "inconclusive"
    assert combine(["inconclusive", "does not hold"]) == "does not hold"


def test_results_json_episodes_are_paired_by_seed():
    ctrls = {"a": {"episodes": [{"seed": 1, "mean_abs_d": 0.1}, {"seed": 2, "mean_abs_d": 0.2},
                                {"seed": 3, "mean_abs_d": float("nan")}]},
             "a@1": {"episodes": [{"seed": 2, "mean_abs_d": 0.4}, {"seed": 1, "mean_abs_d": 0.3}]},
             "b": {"episodes": [{"seed": 2, "mean_abs_d": 0.5}, {"seed": 4, "mean_abs_d": 0.6},
                                {"seed": 1, "mean_abs_d": 0.7, "smoothness": {"steering_tv": 2.0}}]}}
    a, b = episode_values(ctrls, "a", "mean_abs_d"), episode_values(ctrls, "b", "mean_abs_d")
    assert a == [{1: 0.1, 2: 0.2}, {2: 0.4, 1: 0.3}]
    A, B = paired_matrices(a, b)
    assert A.tolist() == [[0.1, 0.2], [0.3, 0.4]] and B.tolist() == [[0.7, 0.5]]
    assert episode_values(ctrls, "b", "smoothness.steering_tv") == [{1: 2.0}]
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_mean(np.zeros((1, 0)))
