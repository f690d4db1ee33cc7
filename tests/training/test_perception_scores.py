"""Scores of a perception estimator (attclf.training.perception_scores)."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.training.perception_scores import score_arrays


def test_scores_by_offset_bin_and_lane_marking():
    truth = np.array([[0.1, 0, 0], [0.3, 0, 0], [0.7, 0, 0], [1.5, 0, 0]])
    est = truth + np.array([[0.1, 0.0, 0.0], [-0.2, 0, 0], [0.0, 0, 0], [0.4, 0.0, 0.0]])
    lane = np.array([True, True, True, False])
    s = score_arrays(est, truth, lane)
    assert s["all"]["n"] == 4 and s["all"]["d"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.16) / 4))
    assert s["d_bins"]["0-0.25"]["d"] == pytest.approx(0.1) and s["d_bins"][">1"]["d"] == pytest.approx(0.4)
    assert s["lane_not_visible"] == {"n": 1, "d": pytest.approx(0.4), "mu": 0.0, "kappa": 0.0}
    assert s["lane_visible"]["n"] == 3
