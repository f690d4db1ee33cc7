"""Data-parallel training with PyTorch DDP under ``torchrun``.

``torchrun --nproc-per-node N -m attclf.cli train ...`` starts N processes; each reads the
``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE`` that torchrun sets, joins one process group
(NCCL on GPUs, gloo on CPUs) and trains a
:class:`~torch.nn.parallel.DistributedDataParallel` copy of the policy. Every rank draws the
same shuffled order; each global batch of ``batch_size`` windows is split into ``WORLD_SIZE``
contiguous parts, one per rank, and DDP all-reduces the gradients. Each rank's loss is
weighted by its share of the batch's valid frames, so the averaged gradient is the gradient
of the one-process loss on the whole batch (to round-off). Rank 0 alone writes the run folder
(checkpoints, logs, config).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn


@dataclass(frozen=True)
class Ranks:
    """This process's place in the job.

    Attributes:
        rank: global rank, 0 .. world - 1.
        world: number of processes.
        local_rank: rank on this machine (its GPU index).
        owns_group: whether :func:`join` created the process group (and so ends it).
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def join(device: str) -> Ranks:
    """The job's ranks: an existing process group, else one started from torchrun's
    environment variables (NCCL for ``cuda``, gloo otherwise), else a single process."""
    if dist.is_available() and dist.is_initialized():
        ranks = Ranks(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    elif int(os.environ.get("WORLD_SIZE", "1")) > 1:
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
        ranks = Ranks(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), owns_group=True)
    else:
        return Ranks()
    if device == "cuda":
        torch.cuda.set_device(ranks.local_rank)
    return ranks


def leave(ranks: Ranks) -> None:
    """End the process group if :func:`join` started it."""
    if ranks.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def wrap(module: nn.Module, ranks: Ranks) -> nn.Module:
    """``module`` for the training step: a DDP copy when distributed, else itself."""
    if not ranks.distributed:
        return module
    on_gpu = next(module.parameters()).device.type == "cuda"
    # The policies' buffers are constants built from the config: nothing to synchronise.
    return nn.parallel.DistributedDataParallel(module, device_ids=[torch.cuda.current_device()] if on_gpu else None,
                                               forward_sync_buffers=False)


def share(index: Tensor, ranks: Ranks) -> Tensor | None:
    """This rank's contiguous part of one global batch ``index (b,)``, or None for a batch
    too small to give every rank a window (every rank skips it alike)."""
    if not ranks.distributed:
        return index
    if index.numel() < ranks.world:
        return None
    return index.tensor_split(ranks.world)[ranks.rank]


def loss_weight(valid: Tensor, ranks: Ranks) -> Tensor | float:
    """``world * n_rank / n_total`` from the ranks' valid-frame counts: each rank's masked-mean
    loss times it makes DDP's gradient average the gradient of the masked mean over the
    whole batch. 1 in a single process."""
    if not ranks.distributed:
        return 1.0
    n = valid.sum().to(torch.float64).reshape(1)
    total = n.clone()
    dist.all_reduce(total)
    return (ranks.world * n / total.clamp(min=1)).to(torch.float32).squeeze(0)
