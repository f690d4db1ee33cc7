"""Scores of a perception estimator (attclf.training.perception_scores)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.training.perception_scores import format_scores, score_arrays


def test_scores_by_offset_bin_and_lane_marking():
    truth = np.array([[0.1, 0, 0], [0.3, 0, 0], [0.7, 0, 0], [1.5, 0, 0]])
    est = truth + np.array([[0.1, 0.0, 0.0], [-0.2, 0, 0], [0.0, 0, 0], [0.4, 0.0, 0.0]])
    lane = np.array([True, True, True, False])
    s = score_arrays(est, truth, lane)
    assert s["all"]["n"] == 4 and s["all"]["d"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.16) / 4))
    assert s["d_bins"]["0-0.25"]["d"] == pytest.approx(0.1) and s["d_bins"][">1"]["d"] == pytest.approx(0.4)
    assert s["lane_not_visible"] == {"n": 1, "d": pytest.approx(0.4), "mu": 0.0, "kappa": 0.0}
    assert s["lane_visible"]["n"] == 3 and "edge_line" not in s
    edged = score_arrays(est, truth, lane, edge_line=np.array([True, False, True, False]))
    assert edged["edge_line"]["d"] == pytest.approx(np.sqrt(0.01 / 2))
    assert edged["no_edge_line"] == {"n": 2, "d": pytest.approx(np.sqrt(0.2 / 2)), "mu": 0.0, "kappa": 0.0}
    text = format_scores({"stage": edged}, "t")
    assert "d, no edge line" in text and f"{np.sqrt(0.1):.3f} (2)" in text


def test_road_errors_are_the_frame_scores_split_by_road(frames):
    from attclf.data.perception import load_frames
    from attclf.training.perception import PerceptionConfig, estimator
    from attclf.training.perception_batches import TARGETS
    from attclf.training.perception_scores import frame_estimates, road_errors, score, score_windows

    from .conftest import POLICY

    torch.manual_seed(0)
    net = estimator(PerceptionConfig(frames=frames, data="", expert_share=0.0, policy=POLICY))
    fs = load_frames(frames, "all")
    single = road_errors(net, fs)
    assert single.road.tolist() == sorted(set(fs.road.tolist())) and single.n.tolist() == [16] * len(single.road)
    # Equal frames per road: the mean of the roads' MSE is the MSE over all frames.
    s = score(net, fs)["all"]
    for j, k in enumerate(("d", "mu", "kappa")):
        assert np.sqrt(single.mse[:, j].mean()) == pytest.approx(s[k], rel=1e-5)
    windows = road_errors(net, fs, seq_len=4)
    assert windows.n.tolist() == [16] * len(windows.road)
    assert np.sqrt(windows.mse[:, 0].mean()) == pytest.approx(score_windows(net, fs, 4)["all"]["d"], rel=1e-5)
    assert single.edge_line.tolist() == [bool(fs.edge_line[fs.road == r][0]) for r in single.road]
    part = single.subset(single.road == single.road[1])
    assert part.road.tolist() == [single.road[1]] and part.mse.shape == part.bias.shape == (1, 3)
    # A road's bias is its frames' mean error, and no larger than its RMSE.
    est = frame_estimates(net, fs).double()
    first = (fs.road == single.road[0]).numpy()
    err = (est - fs.state[:, TARGETS].double()).numpy()[first]
    assert single.bias[0] == pytest.approx(err.mean(0), rel=1e-6, abs=1e-9)
    assert np.all(single.bias**2 <= single.mse * (1 + 1e-9))
