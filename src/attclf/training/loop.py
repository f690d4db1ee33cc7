"""The training loop of ``attclf train``: imitation of the expert's controls (Sec. 5.2).

* Windows of ``seq_len`` frames go through the LSTM from a zero state (truncated BPTT over
  the window); the loss is masked where ``valid`` is False.
* Adam, lr 1e-3 (the paper's), gradient-norm clipping.
* After every epoch: the validation loss, ``last.pt`` and, when the validation control L2
  improved (the term every policy shares, and the one that drives), ``best.pt``.
  ``resume=True`` continues from ``last.pt`` exactly: model, optimizer, torch RNG, epoch;
  the shuffling of epoch ``e`` depends only on ``(seed, e)``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from attclf.devices import resolve_device as _resolve
from attclf.policies.checkpoint import load_checkpoint, load_state, save_checkpoint
from attclf.policies.policies import PolicyNet, build_policy, image_encoder, policy_inputs
from attclf.training.batches import Batch, WindowCache, Windows, loader_batches
from attclf.training.config import TrainConfig, TrainConfigError, TrainingError
from attclf.training.data import check_dataset, in_memory, with_data_spread
from attclf.training.distributed import Ranks, join, leave, loss_weight, wrap
from attclf.training.losses import imitation_loss
from attclf.training.runfolder import (
    check_batch,
    check_resumable,
    check_terms,
    dataset_identity,
    run_lock,
    write_config,
)
from attclf.training.runlog import RunLogger, write_history
from attclf.training.teacher import Teacher, load_teacher, teacher_loss
from attclf.training.trainee import Trainee, privilege
from attclf.training.warmup import warm_up


@dataclass
class FitResult:
    """What :func:`fit` leaves behind.

    Attributes:
        net: the network after the last epoch.
        history: one metrics dict per epoch (all epochs, including resumed ones).
        best_val: lowest validation control L2 (the epoch ``best.pt`` holds).
        output: the run folder.
        rank: this process's rank under DDP (0 in a single process; only rank 0 writes).
    """

    net: PolicyNet
    history: list[dict]
    best_val: float
    output: Path
    rank: int = 0


def _forward(model: torch.nn.Module, batch: Batch, cfg: TrainConfig,
             teacher: Teacher | None = None) -> dict[str, torch.Tensor]:
    """The loss terms of ``model`` (a :class:`Trainee` or its DDP copy) on ``batch``: the
    imitation loss, plus ``cfg.teacher_weight`` times the teacher's terms with a teacher
    (:mod:`attclf.training.teacher`)."""
    inputs = policy_inputs(cfg.policy.kind, batch["state"], batch.get("image"), batch.get("obstacles"),
                           batch.get("obstacle_present"))
    out = model(inputs, batch["state"])
    terms = imitation_loss(out, batch, cfg.loss, cfg.policy.heads.scaling, cfg.policy.vehicle)
    if teacher is None:
        return terms
    extra = teacher_loss(out.heads, teacher.targets(batch["state"]), batch["valid"], cfg.policy.vehicle)
    loss = terms.pop("loss") + cfg.teacher_weight * (extra["teacher_attention"] + extra["teacher_u_ref"])
    return {**terms, **extra, "loss": loss}


def resolve_device(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``device`` ``auto`` resolved and the CPU thread count made explicit;
    raises :class:`TrainConfigError` for a device or ``amp`` this machine cannot run."""
    device = _resolve(cfg.device, TrainConfigError)
    if cfg.amp and device != "cuda":
        raise TrainConfigError(f"--amp true needs the CUDA device, but the run is on {device!r}")
    return dataclasses.replace(cfg, device=device, threads=cfg.threads or torch.get_num_threads())


def train_step(model: torch.nn.Module, opt: torch.optim.Optimizer, batch: Batch, cfg: TrainConfig,
               ranks: Ranks = Ranks(), where: str = "training step",
               teacher: Teacher | None = None) -> dict[str, torch.Tensor]:
    """One optimizer step on ``batch``: forward, imitation loss (and the ``teacher``'s terms),
    backward (gradients all-reduced under DDP), gradient-norm clipping, Adam. ``model``: the
    policy or its DDP copy, through a :class:`Trainee`. Returns the loss terms (detached
    scalars; under DDP those of the whole batch).
    A non-finite loss raises :class:`TrainingError` (naming ``where``) before the backward
    pass, so the weights never see it."""
    terms = _forward(model, batch, cfg, teacher)
    check_terms(terms, where)
    weight = loss_weight(batch["valid"], ranks)
    opt.zero_grad(set_to_none=True)
    (terms["loss"] * weight).backward()
    if cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    terms = {k: v.detach() for k, v in terms.items()}
    if ranks.distributed:
        stacked = torch.stack(list(terms.values())) * weight / ranks.world
        torch.distributed.all_reduce(stacked)
        terms = dict(zip(terms, stacked))
    return terms


def evaluate_loss(net: PolicyNet, dataset: Windows, cfg: TrainConfig,
                  teacher: Teacher | None = None) -> dict[str, float]:
    """Loss terms over ``dataset`` (with the ``teacher``'s terms when given), each weighted by
    its batch's valid-frame count (the QP on the network's own estimates, as deployed)."""
    device = next(net.parameters()).device
    model = Trainee(net)
    loader = loader_batches(dataset, cfg.batch_size, num_workers=cfg.num_workers, device=device)
    sums: dict[str, float] = {}
    total = 0
    net.eval()
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if cfg.val_max_batches and i >= cfg.val_max_batches:
                break
            check_batch(batch, f"validation batch {i + 1}")
            n = int(batch["valid"].sum())
            for k, v in _forward(model, batch, cfg, teacher).items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            total += n
    return {k: v / max(total, 1) for k, v in sums.items()}


def _on_device(data: Windows, device: str) -> Windows:
    return data.to(device) if isinstance(data, WindowCache) else data


def fit(cfg: TrainConfig, train_set: Windows, val_set: Windows) -> FitResult:
    """Train ``cfg.policy`` on ``train_set``; validate on ``val_set`` after every epoch.

    With ``cfg.loss.state_mean == "l2"`` and no ``mean_scale`` the data's spread is measured
    on ``train_set`` first; the run's ``config.json`` and checkpoints hold the measured values.
    """
    threads = torch.get_num_threads()
    cfg = resolve_device(cfg)
    torch.set_num_threads(cfg.threads)
    ranks = join(cfg.device)
    try:
        return _fit(cfg, train_set, val_set, ranks)
    finally:
        leave(ranks)
        torch.set_num_threads(threads)


def _fit(cfg: TrainConfig, train_set: Windows, val_set: Windows, ranks: Ranks) -> FitResult:
    check_dataset(train_set, cfg, "training")
    check_dataset(val_set, cfg, "validation")
    data_id = {"train": dataset_identity(train_set), "val": dataset_identity(val_set)}
    teacher = load_teacher(cfg)
    out = Path(cfg.output)
    last_path = out / "last.pt"
    if last_path.exists() and not cfg.resume:
        raise TrainingError(f"{last_path} exists: pass --resume true to continue it, or another --output")
    if cfg.resume and not last_path.exists():
        raise TrainingError(f"--resume true: no {last_path} to continue; drop --resume or pick the run's --output")
    # Rank 0 alone writes the run folder, under its lock.
    with run_lock(out) if ranks.is_main else contextlib.nullcontext():
        train_set, val_set = (_on_device(in_memory(ds, cfg), cfg.device) for ds in (train_set, val_set))
        cfg = with_data_spread(cfg, train_set)
        return _train(cfg, train_set, val_set, ranks, data_id, teacher)


def _train(cfg: TrainConfig, train_set: Windows, val_set: Windows, ranks: Ranks,
           data_id: dict, teacher: Teacher | None = None) -> FitResult:
    from tqdm import tqdm

    out = Path(cfg.output)
    last_path, best_path = out / "last.pt", out / "best.pt"
    torch.manual_seed(cfg.seed)
    net = build_policy(cfg.policy).to(cfg.device)
    if cfg.amp and cfg.policy.uses_image:
        image_encoder(net).autocast_dtype = torch.bfloat16
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, step, best_val, history = 0, 0, float("inf"), []
    if cfg.resume:
        ckpt = load_checkpoint(last_path)
        check_resumable(ckpt, cfg, data_id)
        load_state(net, ckpt["model"], str(last_path))
        opt.load_state_dict(ckpt["optimizer"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        start_epoch, step, best_val = ckpt["epoch"], ckpt["global_step"], ckpt["best_val"]
        history = list(ckpt["history"])
    trainee = Trainee(net, cfg.detach_estimates)
    model = wrap(trainee, ranks)
    main = ranks.is_main
    if main:
        write_config(out, cfg)
    logger = RunLogger(out) if main else None
    progress = cfg.progress and main
    saved: dict[str, Any] = dict(train_config=cfg, dataset=data_id)
    try:
        if teacher is not None and logger is not None:
            logger.log("teacher", step, {"path": teacher.path, "weights_sha256": teacher.weights_sha256,
                                         "epoch": teacher.epoch, "weight": cfg.teacher_weight})
        if cfg.perception and cfg.policy.uses_image and start_epoch == 0:
            start_from_perception(net, cfg, logger, progress)
        elif cfg.warmup_steps and cfg.policy.uses_image and start_epoch == 0:
            warm = warm_up(net, train_set, cfg, ranks)
            if logger is not None:
                logger.log("warmup", 0, warm)
            if progress:
                print(f"[{cfg.policy.kind}] warm-up: {warm['steps']} steps, L2 {warm['loss']:.4f} "
                      f"({warm['seconds']:.0f} s)")
        if cfg.freeze_perception and cfg.policy.uses_image:
            from attclf.training.perception_init import freeze_perceived

            freeze_perceived(net)
        for epoch in range(start_epoch, cfg.epochs):
            # The order of epoch e depends on (seed, e) only, so a resumed run replays it.
            gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
            loader = loader_batches(train_set, cfg.batch_size, shuffle=True, gen=gen, num_workers=cfg.num_workers,
                                    device=cfg.device, ranks=ranks)
            per_epoch = -(-len(train_set) // cfg.batch_size)
            n_batches = min(per_epoch, cfg.max_batches) if cfg.max_batches else per_epoch
            trainee.privilege = privilege(epoch, cfg.privileged_epochs)
            net.train()
            sums: dict[str, float] = {}
            frames, t0 = 0, time.perf_counter()
            bar = tqdm(total=n_batches, desc=f"{cfg.policy.kind} epoch {epoch + 1}/{cfg.epochs}",
                       disable=not progress, leave=False)
            for i, batch in enumerate(loader):
                if i >= n_batches:
                    break
                where = f"step {step + 1} (epoch {epoch + 1}, batch {i + 1})"
                check_batch(batch, where)
                terms = train_step(model, opt, batch, cfg, ranks, where, teacher)
                step += 1
                frames += batch["valid"].numel() * ranks.world
                values = {k: float(v) for k, v in terms.items()}
                for k, v in values.items():
                    sums[k] = sums.get(k, 0.0) + v
                if logger is not None and step % cfg.log_every == 0:
                    logger.log("train_step", step, values)
                bar.set_postfix(loss=f"{values['loss']:.4f}")
                bar.update()
            bar.close()
            train_time = time.perf_counter() - t0
            val = evaluate_loss(net, val_set, cfg, teacher=teacher)
            record = {"epoch": epoch + 1, "step": step, "train_s": train_time, "privilege": trainee.privilege,
                      "samples_per_s": frames / max(train_time, 1e-9),
                      **{f"train_{k}": v / max(n_batches, 1) for k, v in sums.items()},
                      **{f"val_{k}": v for k, v in val.items()}}
            history.append(record)
            if logger is None:  # (not the main rank)
                continue
            logger.log("epoch", step, record)
            # The one term every policy's loss shares and the one that drives: the control L2.
            if val["control"] < best_val:
                best_val = val["control"]
                save_checkpoint(best_path, net, opt, epoch=epoch + 1, global_step=step, best_val=best_val,
                                history=history, **saved)
            save_checkpoint(last_path, net, opt, epoch=epoch + 1, global_step=step, best_val=best_val,
                            history=history, **saved)
            write_history(out / "history.csv", history)
            if progress:
                print(f"[{cfg.policy.kind}] epoch {epoch + 1}/{cfg.epochs}: train {record['train_loss']:.4f} "
                      f"val {val['loss']:.4f}, val control {val['control']:.4f} "
                      f"({record['samples_per_s']:.0f} frames/s)")
    finally:
        if logger is not None:
            logger.close()
    return FitResult(net=net, history=history, best_val=best_val, output=out, rank=ranks.rank)


def start_from_perception(net: PolicyNet, cfg: TrainConfig, logger: RunLogger | None, progress: bool) -> None:
    """Load the perception stage's weights into ``net`` (:func:`attclf.training.perception_init.load_perception`)."""
    from attclf.training.perception_init import load_perception

    if not Path(cfg.perception).is_file():
        raise TrainingError(f"--perception {cfg.perception!r}: no such perception.pt (run the perception stage first)")
    try:
        heads = load_perception(net, cfg.perception)
    except ValueError as exc:
        raise TrainingError(str(exc)) from None
    if logger is not None:
        logger.log("perception", 0, {"path": cfg.perception, "heads": ",".join(heads)})
    if progress:
        print(f"[{cfg.policy.kind}] starts from {cfg.perception} (backbone{''.join(', ' + h for h in heads)})")


def train(cfg: TrainConfig) -> FitResult:
    """Open ``cfg.data``'s training and validation sets and :func:`fit` ``cfg.policy`` on them."""
    from attclf.training.data import open_datasets

    train_set, val_set = open_datasets(cfg)
    return fit(cfg, train_set, val_set)
