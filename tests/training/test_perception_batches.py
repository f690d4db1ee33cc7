"""Batches of the perception stage (attclf.training.perception_batches): windows and frame draws."""

from __future__ import annotations

import pytest
import torch

from attclf.data.perception import FrameSet, load_frames
from attclf.training.perception_batches import TARGETS, frame_sampler, window_starts


def test_windows_never_cross_a_road(frames):
    fs = load_frames(frames, "all")
    starts = window_starts(fs, 4)
    assert len(starts) == 4 * (16 - 3)
    assert torch.all(fs.road[starts] == fs.road[starts + 3])


def _frame_set(n: int, unmarked: int, edgeless: int | None = None) -> FrameSet:
    """``n`` frames, the first ``unmarked`` of roads without a lane line and the first
    ``edgeless`` (default ``unmarked``) of roads without edge lines."""
    visible = torch.ones(n, dtype=torch.bool)
    visible[:unmarked] = False
    edge = torch.ones(n, dtype=torch.bool)
    edge[:unmarked if edgeless is None else edgeless] = False
    state = torch.zeros(n, 6)
    state[:, TARGETS[0]] = torch.arange(n, dtype=torch.float32)  # the frame's index, to find it again
    return FrameSet(torch.zeros(n, 3, 2, 2, dtype=torch.uint8), state, visible, torch.arange(n), edge)


def test_an_unmarked_share_draws_that_share_from_roads_without_a_line():
    fs = _frame_set(1000, 50)
    gen = torch.Generator().manual_seed(0)
    for share, lo, hi in ((0.0, 0.035, 0.065), (0.3, 0.27, 0.33)):
        _, target = frame_sampler(fs, share)(4000, gen)
        rows = target[:, 0].long()
        got = float((~fs.lane_visible[rows]).float().mean())
        assert lo < got < hi, (share, got)
        assert len(torch.unique(rows)) > 500  # uniform within each group, not a few frames
    with pytest.raises(ValueError, match="without"):
        frame_sampler(_frame_set(10, 0), 0.2)


def test_an_edgeless_share_draws_that_share_from_roads_without_edge_lines():
    fs = _frame_set(1000, 20, edgeless=150)
    gen = torch.Generator().manual_seed(1)
    _, target = frame_sampler(fs, edgeless_share=0.4)(4000, gen)
    rows = target[:, 0].long()
    got = float((~fs.edge_line[rows]).float().mean())
    assert 0.37 < got < 0.43, got
    assert len(torch.unique(rows[~fs.edge_line[rows]])) > 120  # every such road's frames, not a few
    with pytest.raises(ValueError, match="edge lines"):
        frame_sampler(_frame_set(10, 0), edgeless_share=0.2)
    with pytest.raises(ValueError, match="one share"):
        frame_sampler(fs, 0.1, 0.1)
