"""attclf.evaluation.metrics: the deviation curve, its AUC, both deviation protocols, the summary."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.evaluation.metrics import (
    AWAY_M,
    deviation_auc,
    deviation_curve,
    obstacle_metrics,
    step_deviation,
    summarize,
    until_exit,
)


def test_until_exit_keeps_the_steps_up_to_the_first_exit():
    np.testing.assert_array_equal(until_exit([0.1, 2.0, 0.3, 2.0], 1), [0.1, 2.0])
    np.testing.assert_array_equal(until_exit([0.1, 0.2], None), [0.1, 0.2])


def test_deviation_curve_and_auc_on_known_values():
    p = deviation_curve([0.0, 0.5, 1.0, 1.5], [0.0, 0.5, 1.0, 1.25, 2.0])
    np.testing.assert_allclose(p, [0.0, 0.25, 0.5, 0.75, 1.0])  # strict "<": |d| = lambda is not below
    lam = np.linspace(0, 2, 2001)
    assert deviation_auc(lam, np.ones_like(lam)) == pytest.approx(1.0)
    # AUC = 1 - E[min(|d|, 2)] / 2 on a fine grid: |d| uniform on [0, 1] -> 1 - 0.25.
    d = np.linspace(0, 1, 10_001)
    assert deviation_auc(lam, deviation_curve(d, lam)) == pytest.approx(0.75, abs=1e-3)
    with pytest.raises(ValueError):
        deviation_curve([], lam)
    with pytest.raises(ValueError):
        deviation_auc([0.0], [1.0])


def test_interventions_count_as_half_the_lane_and_summary():
    np.testing.assert_allclose(step_deviation([0.1, -0.0, -0.3], [False, True, False], 4.0), [0.1, 2.0, 0.3])
    smooth = {"mean_abs_du_omega": 0.1, "mean_abs_du_a": 0.0, "steering_tv": 1.0}
    eps = [{"seed": 5, "abs_d": [0.1, 2.0, 0.3], "step_ms": [1.0, 2.0, 3.0], "interventions": 1, "first_exit": 1,
            "smoothness": smooth},
           {"seed": 6, "abs_d": [0.2, 0.2, 0.2], "step_ms": [1.0, 1.0, 1.0], "interventions": 0, "first_exit": None,
            "smoothness": smooth}]
    s = summarize(eps)
    assert s["mean_deviation_m"] == pytest.approx(3.0 / 6)
    assert s["interventions_per_episode"] == 0.5 and s["off_lane_rate"] == 0.5
    assert s["inference_ms_median"] == 1.0
    assert s["episodes"][0] == {"seed": 5, "mean_abs_d": pytest.approx(0.8), "max_abs_d": 2.0, "interventions": 1,
                                "steps": 3, "mean_abs_d_until_exit": pytest.approx(1.05), "steps_until_exit": 2,
                                "smoothness": smooth, "scene": {}}
    # The paper's protocol: episode 5 ends at its exit (steps 0.1, 2.0), episode 6 runs to the end.
    assert s["mean_deviation_until_exit_m"] == pytest.approx((0.1 + 2.0 + 0.6) / 5)
    assert s["steps_until_exit_mean"] == 2.5
    assert s["deviation_auc_until_exit"] < s["deviation_auc"]
    assert len(s["deviation_curve"]["lambda_m"]) == 101 and s["deviation_curve"]["p"][-1] == pytest.approx(5 / 6)


def test_obstacle_metrics_and_their_summary():
    # One obstacle box at s = 50 +- 2 m: steps within AWAY_M of its ends are near it.
    truths = np.array([[50.0, 1.5, 2.0, 0.9]])
    s = np.array([30.0, 33.5, 40.0, 60.0, 67.5, 70.0])  # gaps to the box: 18, 14.5, 8, 8, 15.5, 18 m
    abs_d = np.array([0.1, 0.2, 0.9, 0.8, 0.3, 0.5])
    rec = obstacle_metrics(abs_d, s, truths, np.array([9.0, 5.0, 1.0, 0.4, 6.0, 7.0]), 0)
    assert AWAY_M == 15.0
    assert rec == {"collisions": 0, "min_clearance": 0.4, "steps_away": 3,
                   "mean_abs_d_away": pytest.approx((0.1 + 0.3 + 0.5) / 3), "obstacles": 1,
                   "obstacles_passed": 1}  # the car's rear ends at 70 - 2.3 m, past the box's front end
    none = obstacle_metrics(abs_d, s, np.zeros((0, 4)), np.full(6, np.inf), 0)
    assert none["min_clearance"] is None and none["steps_away"] == 6 and none["obstacles_passed"] == 0
    near = obstacle_metrics(abs_d[1:3], s[1:3], truths, np.zeros(2), 1)  # ends behind the box
    assert near["mean_abs_d_away"] is None and near["collisions"] == 1 and near["obstacles_passed"] == 0
    smooth = {"mean_abs_du_omega": 0.0, "mean_abs_du_a": 0.0, "steering_tv": 0.0}
    eps = [{"seed": i, "abs_d": list(d), "step_ms": [1.0] * len(d), "interventions": 0, "first_exit": None,
            "smoothness": smooth, **r} for i, (d, r) in enumerate(((abs_d, rec), (abs_d[1:3], near)))]
    out = summarize(eps)
    assert out["collisions_per_episode"] == 0.5 and out["collision_rate"] == 0.5
    assert out["min_clearance_m"] == 0.0 and out["mean_min_clearance_m"] == pytest.approx(0.2)
    assert out["mean_deviation_away_m"] == pytest.approx(0.3) and out["away_steps"] == 3
    assert out["passed_rate"] == 0.5
    assert out["episodes"][1]["collisions"] == 1 and out["episodes"][0]["min_clearance"] == 0.4
    plain = summarize([{k: v for k, v in eps[0].items() if k not in rec}])
    assert "collisions_per_episode" not in plain and "collisions" not in plain["episodes"][0]
