"""DDP with the gloo backend, 2 processes, against one process on the combined batches."""

from __future__ import annotations

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from attclf.policies import BackboneConfig, PolicyConfig, build_policy
from attclf.policies.checkpoint import load_checkpoint
from attclf.training import TrainConfig
from attclf.training.synthetic import SyntheticConfig

H, W = 16, 32
SYN = SyntheticConfig(episodes=5, episode_len=16, seq_len=4, window_stride=4, height=H, width=W, invalid_fraction=0.3)


def config(output: str) -> TrainConfig:
    return TrainConfig(policy=PolicyConfig(kind="att_clf_image", backbone=BackboneConfig(height=H, width=W)),
                       data="synthetic", synthetic=SYN, seq_len=4, epochs=2, batch_size=4, max_batches=2,
                       val_max_batches=1, warmup_steps=2, threads=1, progress=False, output=output)


def _rank(rank: int, world: int, init_file: str, output: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        from attclf.training import train

        train(config(output))
    finally:
        dist.destroy_process_group()


def test_two_gloo_ranks_train_the_weights_of_one_process(tmp_path):
    mp.spawn(_rank, args=(2, str(tmp_path / "init"), str(tmp_path / "ddp")), nprocs=2, join=True)
    from attclf.training import train

    one = train(config(str(tmp_path / "one")))
    ddp = load_checkpoint(tmp_path / "ddp" / "last.pt")
    ref = one.net.state_dict()
    assert ddp["model"].keys() == ref.keys()
    # Adam turns the round-off of the split sums into weight differences of ~1e-6 after 6 steps
    # of lr 1e-3; the training itself moves the weights by ~1e-2.
    torch.manual_seed(0)
    init = build_policy(one.net.config).state_dict()
    assert max(float((ref[k] - init[k]).abs().max()) for k in ref) > 3e-3
    for k in ref:
        assert float((ddp["model"][k] - ref[k]).abs().max()) < 1e-5, k
    for a, b in zip(ddp["history"], one.history):
        assert a["train_control"] == pytest.approx(b["train_control"], rel=1e-5)
        assert a["val_control"] == pytest.approx(b["val_control"], rel=1e-5)
    assert not (tmp_path / "ddp" / "rank1").exists()
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())


def test_every_rank_gets_its_part_of_each_batch():
    from attclf.training.distributed import Ranks, share

    index = torch.arange(7)
    parts = [share(index, Ranks(rank=r, world=3)) for r in range(3)]
    assert torch.equal(torch.cat(parts), index) and [len(p) for p in parts] == [3, 2, 2]
    assert share(torch.arange(2), Ranks(rank=0, world=3)) is None
    assert share(index, Ranks()) is index
