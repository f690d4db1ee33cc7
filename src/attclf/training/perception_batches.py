"""Batches of the perception stage (:mod:`attclf.training.perception`): single frames drawn
from a :class:`~attclf.data.perception.FrameSet` (optionally weighted towards roads without a
lane line) and the starts of windows of consecutive frames of one road."""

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


def frame_sampler(fs: FrameSet, unmarked_share: float):
    """``draw(n, gen) -> (image, target)`` of ``n`` frames of ``fs``: uniform over its frames
    (``unmarked_share`` 0), else each frame from a road without a lane line with probability
    ``unmarked_share``, uniform within each group. Raises ``ValueError`` when a share is asked
    of frames that have no such road."""
    if not unmarked_share:
        return lambda n, gen: sample(fs, n, gen)
    unmarked = torch.nonzero(~fs.lane_visible).flatten()
    marked = torch.nonzero(fs.lane_visible).flatten()
    if not len(unmarked) or not len(marked):
        raise ValueError(f"PerceptionConfig.unmarked_share={unmarked_share} needs frames of roads with and "
                         f"without a lane line; the perception frames have {len(unmarked)} without, "
                         f"{len(marked)} with")

    def draw(n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
        pick = torch.rand(n, generator=gen) < unmarked_share
        idx = torch.where(pick, unmarked[torch.randint(len(unmarked), (n,), generator=gen)],
                          marked[torch.randint(len(marked), (n,), generator=gen)])
        return fs.image[idx], fs.state[idx][:, TARGETS]

    return draw
