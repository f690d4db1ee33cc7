"""Batches of the perception stage (:mod:`attclf.training.perception`): single frames drawn
from a :class:`~attclf.data.perception.FrameSet` (optionally weighted towards roads without a
lane line or without edge lines) and the starts of windows of consecutive frames of one road."""

from __future__ import annotations

import torch
from torch import Tensor

from attclf.data.perception import FrameSet
from attclf.state import DATASET, ESTIMATE

#: Columns of the dataset's state the stage estimates: d [m], mu [rad], kappa [1/m].
TARGETS = DATASET.take(ESTIMATE)


def window_starts(fs: FrameSet, seq_len: int) -> Tensor:
    """First rows of every window of ``seq_len`` consecutive frames of one road (episode) in
    ``fs`` (frames of an episode are stored in order, as :func:`attclf.data.perception.load_frames` reads them)."""
    if len(fs) < seq_len:
        return torch.zeros(0, dtype=torch.int64)
    starts = torch.arange(len(fs) - seq_len + 1)
    return starts[fs.road[starts] == fs.road[starts + seq_len - 1]]


def sample(fs: FrameSet, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """``(image (n, 3, H, W), target (n, 3))``: ``n`` frames of ``fs`` drawn uniformly."""
    idx = torch.randint(len(fs), (n,), generator=gen)
    return fs.image[idx], fs.state[idx][:, TARGETS]


def frame_sampler(fs: FrameSet, unmarked_share: float = 0.0, edgeless_share: float = 0.0):
    """``draw(n, gen) -> (image, target)`` of ``n`` frames of ``fs``: uniform over its frames
    (both shares 0), else each frame from a road without a lane line with probability
    ``unmarked_share`` (or from a road without edge lines with probability ``edgeless_share``),
    uniform within each group. Raises ``ValueError`` when both shares are set, or when a share
    is asked of frames that have no such road, or only such roads."""
    if unmarked_share and edgeless_share:
        raise ValueError(f"frame_sampler: unmarked_share={unmarked_share} and edgeless_share={edgeless_share} "
                         "both set; roads without a lane line are roads without edge lines too, give one share")
    if not unmarked_share and not edgeless_share:
        return lambda n, gen: sample(fs, n, gen)
    share, rare, name, what = ((unmarked_share, ~fs.lane_visible, "unmarked_share", "a lane line") if unmarked_share
                               else (edgeless_share, ~fs.edge_line, "edgeless_share", "edge lines"))
    few, many = torch.nonzero(rare).flatten(), torch.nonzero(~rare).flatten()
    if not len(few) or not len(many):
        raise ValueError(f"PerceptionConfig.{name}={share} needs frames of roads with and without {what}; "
                         f"the perception frames have {len(few)} without, {len(many)} with")

    def draw(n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
        pick = torch.rand(n, generator=gen) < share
        idx = torch.where(pick, few[torch.randint(len(few), (n,), generator=gen)],
                          many[torch.randint(len(many), (n,), generator=gen)])
        return fs.image[idx], fs.state[idx][:, TARGETS]

    return draw
