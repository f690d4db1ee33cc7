"""The training and validation sets of a run, checked against the policy they train."""

from __future__ import annotations

from dataclasses import replace

import torch

from attclf.methods import OBSTACLE_KINDS
from attclf.state import DATASET, ESTIMATE
from attclf.training.batches import WindowCache, Windows, item_nbytes
from attclf.training.config import TrainConfig, TrainingError
from attclf.training.synthetic import synthetic_splits


def open_datasets(cfg: TrainConfig) -> tuple[Windows, Windows]:
    """Training and validation sets in the schema of ``docs/dataset_schema.md``.

    ``data == "synthetic"``: :func:`attclf.training.synthetic.synthetic_splits` of
    ``cfg.synthetic`` (its image size, not the policy's). Otherwise
    ``attclf.data.SequenceDataset(path, split=..., seq_len=...)`` for the ``train`` and
    ``val`` splits.
    """
    if cfg.data == "synthetic":
        # The frames are --synthetic.height x --synthetic.width, checked against the policy
        # like a dataset's (check_dataset), never bent to the policy's size.
        return synthetic_splits(replace(cfg.synthetic, seq_len=cfg.seq_len))
    from attclf.data import SequenceDataset  # h5py and the schema: only for a dataset on disk

    images = cfg.policy.uses_image
    return (SequenceDataset(cfg.data, split="train", seq_len=cfg.seq_len, images=images),
            SequenceDataset(cfg.data, split="val", seq_len=cfg.seq_len, images=images))


def check_dataset(ds: Windows, cfg: TrainConfig, name: str) -> None:
    if len(ds) == 0:
        why = ("" if cfg.data == "synthetic" else
               f": no episode of {cfg.data} in that split gives a window of --seq-len {cfg.seq_len} frames "
               f"(episodes go to train/val/test by a hash of their seed, in the manifest's shares, so a "
               f"dataset of few or short episodes can leave a split without any); generate more episodes")
        raise TrainingError(f"the {name} set is empty{why}")
    item = ds[0]
    missing = {"state", "control", "valid"} - set(item)
    if missing:
        raise TrainingError(f"{name} items lack {sorted(missing)} (docs/dataset_schema.md)")
    if cfg.policy.kind in OBSTACLE_KINDS and "obstacles" not in item:
        raise TrainingError(f"{name} items have no obstacle slots, which policy {cfg.policy.kind!r} needs: train it "
                            f"on an obstacle dataset (attclf generate --obstacles true)")
    if cfg.policy.uses_image:
        bc = cfg.policy.backbone
        shape = tuple(item["image"].shape)
        if shape[1:] != (3, bc.height, bc.width):
            raise TrainingError(f"{name} images are {shape[1:]} but the policy expects (3, {bc.height}, {bc.width}); "
                             f"set --policy.backbone.height and --policy.backbone.width")



def state_spread(dataset: Windows, max_windows: int = 256) -> tuple[float, float, float]:
    """Standard deviations of ``(d, mu, kappa)`` [m, rad, 1/m] over up to ``max_windows``
    windows spread evenly over ``dataset`` (all their frames)."""
    step = max(1, len(dataset) // max_windows)
    states = torch.cat([dataset[i]["state"] for i in range(0, len(dataset), step)]).to(torch.float64)
    cols = states[:, DATASET.take(ESTIMATE)]
    cols = cols[torch.isfinite(cols).all(-1)]
    # A constant quantity (e.g. straight synthetic roads) would divide by zero.
    d, mu, kappa = (max(float(x), 1e-6) for x in cols.std(0))
    return d, mu, kappa


def with_data_spread(cfg: TrainConfig, train_set: Windows) -> TrainConfig:
    """``cfg`` with ``loss.mean_scale`` measured on ``train_set`` where the loss needs it."""
    if cfg.loss.state_mean != "l2" or cfg.loss.mean_scale is not None or not cfg.policy.uses_image:
        return cfg
    return replace(cfg, loss=replace(cfg.loss, mean_scale=state_spread(train_set)))




def in_memory(dataset: Windows, cfg: TrainConfig) -> Windows:
    """``dataset`` decoded once into a :class:`WindowCache` when its windows fit in
    ``cfg.data_cache_gb`` GiB, else ``dataset`` itself (streamed every epoch)."""
    if isinstance(dataset, WindowCache) or not cfg.data_cache_gb:
        return dataset
    if len(dataset) * item_nbytes(dataset) > cfg.data_cache_gb * 2**30:
        return dataset
    return WindowCache(dataset)
