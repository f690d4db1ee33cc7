"""Batches of training windows: decoded once into memory, or streamed through a DataLoader.

:class:`WindowCache` reads every window of a dataset once (HDF5 reading and decompression
happen once per run instead of once per epoch) and serves a batch as one ``index_select``
per field. :func:`loader_batches` yields the batches of a shuffled or ordered pass in the
order ``torch.utils.data.DataLoader(batch_size=..., shuffle=..., generator=gen)`` with
``num_workers=0`` gives, drawing the same numbers from ``gen``, from memory or from disk alike,
so the cached and the streamed path train the same weights bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, cast

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from attclf.training.distributed import Ranks, share

Batch = dict[str, Tensor]


class Windows(Protocol):
    """A map-style dataset of training windows, ``len`` and ``[i] -> {key: tensor}``: a
    ``torch.utils.data.Dataset`` with a length (``SequenceDataset``, ``SyntheticLaneDataset``)
    or a :class:`WindowCache`."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Batch: ...


class WindowCache:
    """Every item of ``dataset`` stacked along a new first axis: ``tensors[key] (N, ...)``.

    Items must be dicts of tensors of one shape per key (``docs/dataset_schema.md``).
    """

    def __init__(self, dataset: Windows) -> None:
        n = len(dataset)
        first = dataset[0]
        self.tensors: dict[str, Tensor] = {k: torch.empty((n, *v.shape), dtype=v.dtype) for k, v in first.items()}
        for i in range(n):
            item = first if i == 0 else dataset[i]
            for k, t in self.tensors.items():
                t[i] = item[k]

    def __len__(self) -> int:
        return next(iter(self.tensors.values())).shape[0]

    def to(self, device: str | torch.device) -> WindowCache:
        """Move every tensor to ``device`` (once, so batches are gathered there)."""
        self.tensors = {k: v.to(device) for k, v in self.tensors.items()}
        return self

    def __getitem__(self, i: int) -> Batch:
        return {k: v[i] for k, v in self.tensors.items()}

    def batch(self, index: Tensor) -> Batch:
        """The windows ``index (b,)`` int64 as one batch ``{key: (b, ...)}``."""
        return {k: v.index_select(0, index) for k, v in self.tensors.items()}


def item_nbytes(dataset: Windows) -> int:
    """Bytes of one item of ``dataset`` (all its tensors)."""
    return sum(t.numel() * t.element_size() for t in dataset[0].values())


def _order(n: int, batch_size: int, shuffle: bool, gen: torch.Generator | None) -> Iterator[Tensor]:
    """Index batches in ``DataLoader``'s order, drawing random numbers as it does: a base seed
    when the iterator is created (from ``gen``, or torch's global generator when ``gen`` is
    None), one permutation, and a second (unused) one when the sampler is pulled past its end."""
    torch.empty((), dtype=torch.int64).random_(generator=gen)
    perm = torch.randperm(n, generator=gen) if shuffle else torch.arange(n)
    full = n // batch_size
    for b in range(full):
        yield perm[b * batch_size:(b + 1) * batch_size]
    if shuffle:
        torch.randperm(n, generator=gen)
    if n % batch_size:
        yield perm[full * batch_size:]


def loader_batches(data: Windows, batch_size: int, *, shuffle: bool = False,
                   gen: torch.Generator | None = None, num_workers: int = 0,
                   device: str | torch.device = "cpu", ranks: Ranks = Ranks()) -> Iterator[Batch]:
    """One pass over ``data`` in batches of ``batch_size`` windows (the last may be smaller).

    A :class:`WindowCache` is served from memory (on its own device); any other dataset
    through a ``DataLoader`` with ``num_workers`` worker processes (which read ahead while the
    step runs), each batch moved to ``device``. Under DDP each rank gets its part of every
    batch (:func:`attclf.training.distributed.share`).
    """
    order = (share(index, ranks) for index in _order(len(data), batch_size, shuffle, gen))
    order = (index for index in order if index is not None)
    if isinstance(data, WindowCache):
        index_device = next(iter(data.tensors.values())).device
        for index in order:
            yield data.batch(index.to(index_device))
        return
    device = torch.device(device)
    # The order is drawn above; the loader's own generator only feeds its worker seeds.
    # (a DataLoader reads any map-style dataset; its annotation asks for the Dataset class)
    loader = DataLoader(cast("Dataset[Batch]", data), batch_sampler=[index.tolist() for index in order], num_workers=num_workers,
                        generator=torch.Generator(), pin_memory=device.type == "cuda")
    for batch in loader:
        yield batch if device.type == "cpu" else {k: v.to(device, non_blocking=True) for k, v in batch.items()}
