"""The training loop of ``attclf train``: imitation of the expert's controls (Sec. 5.2).

* Windows of ``seq_len`` frames go through the LSTM from a zero state (truncated BPTT over
  the window); the loss is masked where ``valid`` is False.
* Adam, lr 1e-3 (the paper's), gradient-norm clipping.
* After every epoch: the validation loss, ``last.pt`` and, when it improved, ``best.pt``.
  ``resume=True`` continues from ``last.pt`` exactly: model, optimizer, torch RNG, epoch;
  the shuffling of epoch ``e`` depends only on ``(seed, e)``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from attclf.policies.checkpoint import CheckpointError, load_checkpoint, load_state, save_checkpoint
from attclf.policies.policies import PolicyNet, build_policy, policy_inputs
from attclf.training.config import RESUME_MAY_CHANGE, TrainConfig, TrainConfigError, TrainingError
from attclf.training.batches import Batch, WindowCache, loader_batches
from attclf.training.data import check_dataset, in_memory, with_data_spread
from attclf.training.losses import imitation_loss
from attclf.training.runlog import RunLogger, write_history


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


def resolve_device(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``device`` ``auto`` resolved and the CPU thread count made explicit;
    raises :class:`TrainConfigError` for a device or ``amp`` this machine cannot run."""
    device = cfg.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise TrainConfigError("--device cuda: torch sees no CUDA GPU on this machine; use --device cpu or auto")
    if cfg.amp and device != "cuda":
        raise TrainConfigError(f"--amp true needs the CUDA device, but the run is on {device!r}")
    return dataclasses.replace(cfg, device=device, threads=cfg.threads or torch.get_num_threads())


def train_step(net: PolicyNet, opt: torch.optim.Optimizer, batch: Batch, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """One optimizer step on ``batch``: forward, imitation loss, backward, gradient-norm
    clipping, Adam. Returns the loss terms (scalars, detached from the graph by the step)."""
    terms = _forward(net, batch, cfg)
    opt.zero_grad(set_to_none=True)
    terms["loss"].backward()
    if cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
    opt.step()
    return {k: v.detach() for k, v in terms.items()}


def evaluate_loss(net: PolicyNet, dataset: Dataset | WindowCache, cfg: TrainConfig) -> dict[str, float]:
    """Loss terms over ``dataset``, each weighted by its batch's valid-frame count."""
    device = next(net.parameters()).device
    loader = loader_batches(dataset, cfg.batch_size, num_workers=cfg.num_workers, device=device)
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


def warm_up(net: PolicyNet, train_set: Dataset | WindowCache, cfg: TrainConfig) -> dict[str, float]:
    """``cfg.warmup_steps`` Adam steps at ``cfg.lr`` (3e-3 measured no better on the demo data)
    on the CNN of ``net`` alone: single frames ``(N, 3, H, W)`` -> ``(d, mu)`` through a
    throw-away linear layer, L2 in units of the data's spread (``cfg.loss.mean_scale``, else
    the heads' scaling). Returns the first and the last step's loss, the wall time [s] and the
    steps run."""
    encoder = net.backbone.encoder
    device = encoder.layers[0].weight.device
    head = torch.nn.Linear(encoder.out_dim, 2).to(device)
    sc = cfg.policy.heads.scaling
    spread = cfg.loss.mean_scale[:2] if cfg.loss.mean_scale is not None else (sc.d[1], sc.mu[1])
    scale = torch.tensor(spread, dtype=torch.float32, device=device)
    opt = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 - 1)
    t0, step, loss, first = time.perf_counter(), 0, float("nan"), float("nan")
    encoder.train()
    while step < cfg.warmup_steps:
        for batch in loader_batches(train_set, cfg.batch_size, shuffle=True, gen=gen, num_workers=cfg.num_workers,
                                    device=device):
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
            if step == 1:
                first = loss
    return {"first_loss": first, "loss": loss, "seconds": time.perf_counter() - t0, "steps": step}


def _on_device(data: Dataset | WindowCache, device: str) -> Dataset | WindowCache:
    return data.to(device) if isinstance(data, WindowCache) else data


def fit(cfg: TrainConfig, train_set: Dataset, val_set: Dataset) -> FitResult:
    """Train ``cfg.policy`` on ``train_set``; validate on ``val_set`` after every epoch.

    With ``cfg.loss.state_mean == "l2"`` and no ``mean_scale`` the data's spread is measured
    on ``train_set`` first; the run's ``config.json`` and checkpoints hold the measured values.
    """
    threads = torch.get_num_threads()
    cfg = resolve_device(cfg)
    torch.set_num_threads(cfg.threads)
    try:
        return _fit(cfg, train_set, val_set)
    finally:
        torch.set_num_threads(threads)


def _fit(cfg: TrainConfig, train_set: Dataset, val_set: Dataset) -> FitResult:
    from tqdm import tqdm

    check_dataset(train_set, cfg, "training")
    check_dataset(val_set, cfg, "validation")
    train_set, val_set = (_on_device(in_memory(ds, cfg), cfg.device) for ds in (train_set, val_set))
    cfg = with_data_spread(cfg, train_set)
    out = Path(cfg.output)
    last_path, best_path = out / "last.pt", out / "best.pt"
    if last_path.exists() and not cfg.resume:
        raise TrainingError(f"{last_path} exists: pass --resume true to continue it, or another --output")
    out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(cfg.seed)
    net = build_policy(cfg.policy).to(cfg.device)
    if cfg.amp and cfg.policy.uses_image:
        net.backbone.encoder.autocast_dtype = torch.bfloat16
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
            loader = loader_batches(train_set, cfg.batch_size, shuffle=True, gen=gen, num_workers=cfg.num_workers,
                                    device=cfg.device)
            per_epoch = -(-len(train_set) // cfg.batch_size)
            n_batches = min(per_epoch, cfg.max_batches) if cfg.max_batches else per_epoch
            net.train()
            sums: dict[str, float] = {}
            frames, t0 = 0, time.perf_counter()
            bar = tqdm(total=n_batches, desc=f"{cfg.policy.kind} epoch {epoch + 1}/{cfg.epochs}",
                       disable=not cfg.progress, leave=False)
            for i, batch in enumerate(loader):
                if i >= n_batches:
                    break
                terms = train_step(net, opt, batch, cfg)
                step += 1
                frames += batch["valid"].numel()
                values = {k: float(v) for k, v in terms.items()}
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
            write_history(out / "history.csv", history)
            if cfg.progress:
                print(f"[{cfg.policy.kind}] epoch {epoch + 1}/{cfg.epochs}: train {record['train_loss']:.4f} "
                      f"val {val['loss']:.4f} ({record['samples_per_s']:.0f} frames/s)")
    finally:
        logger.close()
    return FitResult(net=net, history=history, best_val=best_val, output=out)



def train(cfg: TrainConfig) -> FitResult:
    """Open ``cfg.data``'s training and validation sets and :func:`fit` ``cfg.policy`` on them."""
    from attclf.training.data import open_datasets

    train_set, val_set = open_datasets(cfg)
    return fit(cfg, train_set, val_set)
