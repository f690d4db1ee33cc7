"""``attclf train``: imitation learning of a policy from the expert's controls (Sec. 5.2).

Reads top to bottom: :class:`TrainConfig` and its presets, :func:`open_datasets`,
:func:`fit` (the loop), :func:`main`. The losses live in :mod:`attclf.policies.losses`, the
checkpoint format in :mod:`attclf.policies.checkpoint`.

* Windows of ``seq_len`` frames go through the LSTM from a zero state (truncated BPTT over
  the window); the loss is masked where ``valid`` is False.
* Adam, lr 1e-3 (the paper's), gradient-norm clipping.
* After every epoch: the validation loss, ``last.pt`` and, when it improved, ``best.pt``.
  ``--resume true`` continues from ``last.pt`` exactly: model, optimizer, torch RNG, epoch;
  the shuffling of epoch ``e`` depends only on ``(seed, e)``.
* Logs: ``metrics.jsonl`` (one JSON object per logged step and per epoch) and
  ``history.csv`` always; TensorBoard event files too when the ``tensorboard`` package is
  installed (it is not a dependency).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset

from attclf.config import add_dataclass_args, dataclass_from_args
from attclf.policies.backbone import BackboneConfig
from attclf.policies.checkpoint import CheckpointError, load_checkpoint, load_state, save_checkpoint
from attclf.policies.heads import HeadConfig
from attclf.policies.losses import LossConfig, imitation_loss
from attclf.policies.policies import PolicyConfig, PolicyNet, build_policy, policy_inputs
from attclf.policies.synthetic import SyntheticConfig, synthetic_splits


@dataclass(frozen=True)
class TrainConfig:
    """Imitation training of one policy.

    Attributes:
        policy: the network and its QP.
        loss: weights of the loss terms.
        data: dataset folder written by ``attclf generate`` (its demo preset writes
            ``data/demo``), or ``synthetic`` for the built-in synthetic dataset (tests, benchmarks).
        output: run folder (checkpoints, logs).
        seq_len: frames per training window (truncated BPTT length).
        epochs: passes over the training set.
        batch_size: windows per optimizer step.
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        grad_clip: largest gradient norm (0 = no clipping).
        seed: seed of the initialization and the shuffling.
        threads: torch CPU threads (0 = torch's default).
        num_workers: DataLoader worker processes.
        max_batches: optimizer steps per epoch at most (0 = the whole training set).
        val_max_batches: validation batches per epoch at most (0 = all).
        log_every: optimizer steps between step-level log records.
        progress: show tqdm progress bars.
        resume: continue from ``<output>/last.pt`` (it must exist and match this config).
        warmup_steps: Adam steps of a single-frame warm-up of the CNN before the windowed
            training (0 = none): the encoder and a throw-away linear layer regress d and mu
            (L2, in units of the data's spread) from each frame alone, so the vision features
            exist before the LSTM, the Gaussian heads and the sensor inputs can settle on a
            shortcut that ignores them. Image policies only; skipped on resume.
        synthetic: the synthetic dataset, when ``data`` is ``synthetic`` (its seq_len, height
            and width are taken from seq_len and the backbone).
    """

    policy: PolicyConfig = field(default_factory=PolicyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: str = "data/demo"
    output: str = "runs/train"
    seq_len: int = 8
    epochs: int = 4
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 0
    num_workers: int = 0
    max_batches: int = 0
    val_max_batches: int = 0
    log_every: int = 10
    progress: bool = True
    resume: bool = False
    warmup_steps: int = 0
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def __post_init__(self) -> None:
        for name in ("seq_len", "epochs", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("threads", "num_workers", "max_batches", "val_max_batches", "warmup_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"TrainConfig.lr must be positive, got {self.lr!r}")
        if not (self.weight_decay >= 0 and self.grad_clip >= 0):
            raise ValueError(f"TrainConfig needs weight_decay >= 0 and grad_clip >= 0, got "
                             f"{self.weight_decay!r}, {self.grad_clip!r}")
        if not self.data:
            raise ValueError("TrainConfig.data must name a dataset folder or 'synthetic'")


def demo_preset() -> TrainConfig:
    """Each policy on the ~10k-frame demo dataset in a few minutes on a 2-core CPU.

    Departures from the paper's settings, all so that the image policies see the lane in the
    short CPU budget (docs/policies.md, "Known problem"; measured there): the sky above the
    horizon (rows 0-19 of 64) is cropped, like the paper's region of interest; the sensors
    stay out of the estimate heads (``sensors_to_estimates=False``); the state means are fitted
    with L2 in units of the data's spread (``state_mean="l2"``); and 300 single-frame warm-up
    steps train the CNN on d and mu first. Adam runs at the paper's 1e-3: 3e-3 saturates the
    LSTM gates and the estimates go constant.
    """
    policy = PolicyConfig(backbone=BackboneConfig(crop_top=20), heads=HeadConfig(sensors_to_estimates=False))
    return TrainConfig(policy=policy, loss=LossConfig(state_mean="l2"), data="data/demo", output="runs/train-demo",
                       seq_len=8, epochs=6, batch_size=8, lr=1e-3, warmup_steps=300,
                       synthetic=SyntheticConfig(episodes=100, episode_len=100, seq_len=8, window_stride=8))


def paper_preset() -> TrainConfig:
    """The paper's scale: the ~200k-frame dataset of ``attclf generate --preset paper`` at
    200 x 320 (VISTA's frame size after resizing), longer windows, bigger batches, many
    epochs. Hours on a CPU."""
    policy = PolicyConfig(backbone=BackboneConfig(height=200, width=320, crop_top=60))  # sky: rows 0-59
    return TrainConfig(policy=policy, data="data/paper", output="runs/train-paper", seq_len=16, epochs=30,
                       batch_size=32, num_workers=4, log_every=50)


PRESETS = {"demo": demo_preset, "paper": paper_preset}

# Fields that may differ between a run and its resumption without changing its numbers.
RESUME_MAY_CHANGE = {"epochs", "resume", "progress", "output", "data", "num_workers", "threads", "log_every"}


# ----------------------------------------------------------------------------------- data


def open_datasets(cfg: TrainConfig) -> tuple[Dataset, Dataset]:
    """Training and validation sets in the schema of ``docs/dataset_schema.md``.

    ``data == "synthetic"``: :func:`attclf.policies.synthetic.synthetic_splits`. Otherwise
    ``attclf.data.SequenceDataset(path, split=..., seq_len=...)`` for the ``train`` and
    ``val`` splits.
    """
    if cfg.data == "synthetic":
        return synthetic_splits(replace(cfg.synthetic, seq_len=cfg.seq_len,
                                        height=cfg.policy.backbone.height, width=cfg.policy.backbone.width))
    try:
        from attclf.data import SequenceDataset
    except ImportError as exc:
        raise RuntimeError(f"--data {cfg.data!r} needs attclf.data.SequenceDataset, which this checkout "
                           f"lacks ({exc}); use --data synthetic") from exc
    images = cfg.policy.uses_image
    return (SequenceDataset(cfg.data, split="train", seq_len=cfg.seq_len, images=images),
            SequenceDataset(cfg.data, split="val", seq_len=cfg.seq_len, images=images))


def _check_dataset(ds: Dataset, cfg: TrainConfig, name: str) -> None:
    if len(ds) == 0:
        raise ValueError(f"the {name} set is empty")
    item = ds[0]
    missing = {"state", "control", "valid"} - set(item)
    if missing:
        raise ValueError(f"{name} items lack {sorted(missing)} (docs/dataset_schema.md)")
    if cfg.policy.uses_image:
        bc = cfg.policy.backbone
        shape = tuple(item["image"].shape)
        if shape[1:] != (3, bc.height, bc.width):
            raise ValueError(f"{name} images are {shape[1:]} but the policy expects (3, {bc.height}, {bc.width}); "
                             f"set --policy.backbone.height and --policy.backbone.width")


# -------------------------------------------------------------------------------- logging


class RunLogger:
    """``metrics.jsonl`` always; TensorBoard scalars as well when ``tensorboard`` imports."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "metrics.jsonl"
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(folder / "tb"))
        except ImportError:
            pass

    def log(self, kind: str, step: int, values: dict[str, float]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"kind": kind, "step": step, **values}) + "\n")
        if self.writer is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)):
                    self.writer.add_scalar(f"{kind}/{k}", v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _write_history(path: Path, history: list[dict]) -> None:
    keys = sorted({k for rec in history for k in rec})
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)


# ----------------------------------------------------------------------------------- loop


@dataclass
class FitResult:
    """What :func:`fit` leaves behind.

    Attributes:
        net: the network after the last epoch.
        history: one metrics dict per epoch (all epochs, including resumed ones).
        best_val: lowest validation loss.
        output: the run folder.
    """

    net: PolicyNet
    history: list[dict]
    best_val: float
    output: Path


def _forward(net: PolicyNet, batch: dict[str, torch.Tensor], cfg: TrainConfig) -> dict[str, torch.Tensor]:
    inputs = policy_inputs(net.kind, batch["state"], batch.get("image"))
    return imitation_loss(net(inputs), batch, cfg.loss, cfg.policy.heads.scaling, cfg.policy.vehicle)


def evaluate_loss(net: PolicyNet, dataset: Dataset, cfg: TrainConfig) -> dict[str, float]:
    """Loss terms over ``dataset``, each weighted by its batch's valid-frame count."""
    loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=False, num_workers=cfg.num_workers)
    sums: dict[str, float] = {}
    total = 0
    net.eval()
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if cfg.val_max_batches and i >= cfg.val_max_batches:
                break
            n = int(batch["valid"].sum())
            for k, v in _forward(net, batch, cfg).items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            total += n
    return {k: v / max(total, 1) for k, v in sums.items()}


def _config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _config_diff(a.get(k), b.get(k), f"{prefix}{k}.")]
    norm = lambda x: tuple(x) if isinstance(x, list) else x  # noqa: E731
    return [] if norm(a) == norm(b) else [f"{prefix[:-1]}: {a!r} != {b!r}"]


def _check_resumable(ckpt: dict, cfg: TrainConfig) -> None:
    stored = dict(ckpt.get("train_config") or {})
    now = dataclasses.asdict(cfg)
    for key in RESUME_MAY_CHANGE:
        stored.pop(key, None)
        now.pop(key, None)
    diff = _config_diff(stored, now)
    if diff:
        raise CheckpointError("cannot resume: the checkpoint was trained with a different config ("
                              + "; ".join(diff[:8]) + ")")


def state_spread(dataset: Dataset, max_windows: int = 256) -> tuple[float, float, float]:
    """Standard deviations of ``(d, mu, kappa)`` [m, rad, 1/m] over up to ``max_windows``
    windows spread evenly over ``dataset`` (all their frames)."""
    step = max(1, len(dataset) // max_windows)
    states = torch.cat([dataset[i]["state"] for i in range(0, len(dataset), step)]).to(torch.float64)
    cols = states[:, [1, 2, 5]]
    cols = cols[torch.isfinite(cols).all(-1)]
    # A constant quantity (e.g. straight synthetic roads) would divide by zero.
    return tuple(max(float(x), 1e-6) for x in cols.std(0))


def _with_data_spread(cfg: TrainConfig, train_set: Dataset) -> TrainConfig:
    """``cfg`` with ``loss.mean_scale`` measured on ``train_set`` where the loss needs it."""
    if cfg.loss.state_mean != "l2" or cfg.loss.mean_scale is not None or not cfg.policy.uses_image:
        return cfg
    return replace(cfg, loss=replace(cfg.loss, mean_scale=state_spread(train_set)))


def warm_up(net: PolicyNet, train_set: Dataset, cfg: TrainConfig) -> dict[str, float]:
    """``cfg.warmup_steps`` Adam steps at ``cfg.lr`` (3e-3 measured no better on the demo data)
    on the CNN of ``net`` alone: single frames ``(N, 3, H, W)`` -> ``(d, mu)`` through a
    throw-away linear layer, L2 in units of the data's spread (``cfg.loss.mean_scale``, else
    the heads' scaling). Returns the last step's loss, the wall time [s] and the steps run."""
    encoder = net.backbone.encoder
    head = torch.nn.Linear(encoder.out_dim, 2)
    sc = cfg.policy.heads.scaling
    spread = cfg.loss.mean_scale[:2] if cfg.loss.mean_scale is not None else (sc.d[1], sc.mu[1])
    scale = torch.tensor(spread, dtype=torch.float32)
    opt = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 - 1)
    t0, step, loss = time.perf_counter(), 0, float("nan")
    encoder.train()
    while step < cfg.warmup_steps:
        for batch in DataLoader(train_set, batch_size=cfg.batch_size, shuffle=True, generator=gen,
                                num_workers=cfg.num_workers):
            if step >= cfg.warmup_steps:
                break
            # Every other frame: neighbours in a window look almost alike, and this halves
            # the CNN's cost per step.
            image = batch["image"][:, ::2].flatten(0, 1)
            target = batch["state"][:, ::2, 1:3].flatten(0, 1).to(torch.float32) / scale
            ok = torch.isfinite(target).all(-1)
            err = (head(encoder(image)) - torch.where(ok[:, None], target, 0.0)) ** 2
            terms = torch.where(ok, err.mean(-1), 0.0).sum() / ok.sum().clamp(min=1)
            opt.zero_grad(set_to_none=True)
            terms.backward()
            opt.step()
            step, loss = step + 1, float(terms.detach())
    return {"loss": loss, "seconds": time.perf_counter() - t0, "steps": step}


def fit(cfg: TrainConfig, train_set: Dataset, val_set: Dataset) -> FitResult:
    """Train ``cfg.policy`` on ``train_set``; validate on ``val_set`` after every epoch.

    With ``cfg.loss.state_mean == "l2"`` and no ``mean_scale`` the data's spread is measured
    on ``train_set`` first; the run's ``config.json`` and checkpoints hold the measured values.
    """
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    _check_dataset(train_set, cfg, "training")
    _check_dataset(val_set, cfg, "validation")
    cfg = _with_data_spread(cfg, train_set)
    out = Path(cfg.output)
    last_path, best_path = out / "last.pt", out / "best.pt"
    if last_path.exists() and not cfg.resume:
        raise FileExistsError(f"{last_path} exists: pass --resume true to continue it, or another --output")
    out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(cfg.seed)
    net = build_policy(cfg.policy)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, step, best_val, history = 0, 0, float("inf"), []
    if cfg.resume:
        ckpt = load_checkpoint(last_path)
        _check_resumable(ckpt, cfg)
        load_state(net, ckpt["model"], str(last_path))
        opt.load_state_dict(ckpt["optimizer"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        start_epoch, step, best_val = ckpt["epoch"], ckpt["global_step"], ckpt["best_val"]
        history = list(ckpt["history"])
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    logger = RunLogger(out)
    try:
        if cfg.warmup_steps and cfg.policy.uses_image and start_epoch == 0:
            warm = warm_up(net, train_set, cfg)
            logger.log("warmup", 0, warm)
            if cfg.progress:
                print(f"[{cfg.policy.kind}] warm-up: {warm['steps']} steps, L2 {warm['loss']:.4f} "
                      f"({warm['seconds']:.0f} s)")
        for epoch in range(start_epoch, cfg.epochs):
            # The order of epoch e depends on (seed, e) only, so a resumed run replays it.
            gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
            loader = DataLoader(train_set, batch_size=cfg.batch_size, shuffle=True, generator=gen,
                                num_workers=cfg.num_workers)
            n_batches = min(len(loader), cfg.max_batches) if cfg.max_batches else len(loader)
            net.train()
            sums: dict[str, float] = {}
            frames, t0 = 0, time.perf_counter()
            bar = tqdm(total=n_batches, desc=f"{cfg.policy.kind} epoch {epoch + 1}/{cfg.epochs}",
                       disable=not cfg.progress, leave=False)
            for i, batch in enumerate(loader):
                if i >= n_batches:
                    break
                terms = _forward(net, batch, cfg)
                opt.zero_grad(set_to_none=True)
                terms["loss"].backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                opt.step()
                step += 1
                frames += batch["valid"].numel()
                values = {k: float(v.detach()) for k, v in terms.items()}
                for k, v in values.items():
                    sums[k] = sums.get(k, 0.0) + v
                if step % cfg.log_every == 0:
                    logger.log("train_step", step, values)
                bar.set_postfix(loss=f"{values['loss']:.4f}")
                bar.update()
            bar.close()
            train_time = time.perf_counter() - t0
            val = evaluate_loss(net, val_set, cfg)
            record = {"epoch": epoch + 1, "step": step, "train_s": train_time,
                      "samples_per_s": frames / max(train_time, 1e-9),
                      **{f"train_{k}": v / max(n_batches, 1) for k, v in sums.items()},
                      **{f"val_{k}": v for k, v in val.items()}}
            history.append(record)
            logger.log("epoch", step, record)
            if val["loss"] < best_val:
                best_val = val["loss"]
                save_checkpoint(best_path, net, opt, train_config=cfg, epoch=epoch + 1, global_step=step,
                                best_val=best_val, history=history)
            save_checkpoint(last_path, net, opt, train_config=cfg, epoch=epoch + 1, global_step=step,
                            best_val=best_val, history=history)
            _write_history(out / "history.csv", history)
            if cfg.progress:
                print(f"[{cfg.policy.kind}] epoch {epoch + 1}/{cfg.epochs}: train {record['train_loss']:.4f} "
                      f"val {val['loss']:.4f} ({record['samples_per_s']:.0f} frames/s)")
    finally:
        logger.close()
    return FitResult(net=net, history=history, best_val=best_val, output=out)


# ------------------------------------------------------------------------------------ CLI


def parse_config(argv: list[str] | None) -> TrainConfig:
    """``--preset NAME`` picks the base config; every other flag overrides one field."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="demo",
                     help="base configuration the other flags override (default: demo)")
    known, _ = pre.parse_known_args(argv)
    parser = argparse.ArgumentParser(prog="attclf train", parents=[pre],
                                     description="Train a policy by imitation of the expert (Sec. 5.2).")
    add_dataclass_args(parser, TrainConfig)
    ns = parser.parse_args(argv)
    return dataclass_from_args(ns, TrainConfig, base=PRESETS[known.preset]())


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(argv)
    train_set, val_set = open_datasets(cfg)
    result = fit(cfg, train_set, val_set)
    if cfg.policy.kind in ("att_clf_image", "att_clf_state"):
        from attclf.policies.attention import attention_profile, plot_attention_profile

        net = result.net
        best = result.output / "best.pt"
        if best.exists():
            from attclf.policies.checkpoint import load_net

            net = load_net(best)
        plot_attention_profile(attention_profile(net, val_set), result.output / "attention_profile.png")
    last = result.history[-1] if result.history else {}
    print(json.dumps({"output": str(result.output), "best_val": result.best_val,
                      "epochs": len(result.history), "last": last}, indent=2))
    return 0
