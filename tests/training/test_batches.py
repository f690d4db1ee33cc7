"""Batches from memory: DataLoader's order and random draws, the same weights as streaming."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.utils.data import DataLoader

from attclf.policies import BackboneConfig, PolicyConfig
from attclf.training import TrainConfig, fit
from attclf.training.batches import WindowCache, loader_batches
from attclf.training.synthetic import SyntheticConfig, synthetic_splits

H, W = 16, 32
SYN = SyntheticConfig(episodes=5, episode_len=20, seq_len=4, window_stride=4, height=H, width=W)


@pytest.fixture(scope="module")
def data():
    return synthetic_splits(SYN, val_episodes=2)


@pytest.mark.parametrize("n_items, batch_size, shuffle, stop", [(25, 4, True, None), (24, 4, True, None),
                                                                 (25, 4, True, 3), (25, 4, False, None)])
def test_cache_gives_dataloaders_batches_and_random_draws(data, n_items, batch_size, shuffle, stop):
    ds = torch.utils.data.Subset(data[0], range(n_items))
    cache = WindowCache(ds)
    runs = []
    for source in (ds, cache):
        torch.manual_seed(7)
        gen = torch.Generator().manual_seed(3) if shuffle else None
        got = []
        it = (DataLoader(ds, batch_size=batch_size, shuffle=shuffle, generator=gen) if source is ds
              else loader_batches(cache, batch_size, shuffle=shuffle, gen=gen))
        for i, batch in enumerate(it):
            if stop is not None and i >= stop:
                break
            got.append(batch)
        after = (gen.get_state() if gen is not None else None, torch.get_rng_state())
        runs.append((got, after))
    (a, a_rng), (b, b_rng) = runs
    assert len(a) == len(b) == (stop or -(-n_items // batch_size))
    for x, y in zip(a, b):
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x if k != "control")
        assert torch.equal(x["control"].nan_to_num(), y["control"].nan_to_num())
    assert all(torch.equal(p, q) for p, q in zip(a_rng, b_rng) if p is not None)


def test_cached_and_streamed_windows_train_the_same_weights(tmp_path, data):
    base = TrainConfig(policy=PolicyConfig(kind="att_clf_image", backbone=BackboneConfig(height=H, width=W)),
                       seq_len=4, epochs=2, batch_size=4, progress=False, synthetic=SYN, max_batches=3,
                       val_max_batches=2, threads=1, warmup_steps=2, output=str(tmp_path / "cached"))
    cached = fit(base, *data)
    streamed = fit(dataclasses.replace(base, data_cache_gb=0.0, output=str(tmp_path / "streamed")), *data)
    sa, sb = cached.net.state_dict(), streamed.net.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    strip = lambda h: {k: v for k, v in h.items() if k not in ("train_s", "samples_per_s")}  # noqa: E731
    assert [strip(h) for h in cached.history] == [strip(h) for h in streamed.history]
