"""attclf.evaluation.metrics: the deviation curve, its AUC, both deviation protocols, the summary."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.evaluation.metrics import (
    deviation_auc,
    deviation_curve,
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
