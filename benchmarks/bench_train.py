"""Training throughput: the real training step of each policy next to the bare CNN, and where
a step's time goes.

    .venv/bin/python benchmarks/bench_train.py [--data PATH|synthetic] [--steps 30] [--threads 1]
        [--preset demo|paper] [--device cpu|cuda] [--amp] [--streamed]

For each policy kind, in one run and on the same batches: frames/s of the training step that
``attclf train`` runs (:func:`attclf.training.loop.train_step` through a
:class:`~attclf.training.trainee.Trainee`, on batches served the way :func:`attclf.training.fit`
serves them), and of the bare CNN of the same shape (the policy's
:class:`~attclf.policies.backbone.ConvEncoder`: five 3x3 convolutions + GroupNorm + ReLU on the
cropped frame, channels_last, forward + backward + Adam on the same frames). The ratio is the
figure of merit (timings on a shared machine drift; ratios measured side by side do not).

The breakdown times the same step in stages, cut at the stage boundaries (the outputs of the
CNN, the LSTM, the heads and the QP are detached and re-attached, so every stage's forward and
backward is timed on its own; the arithmetic is the step's): data (the next batch), CNN, LSTM,
heads (MLPs + decoding), QP forward and backward (the att-CLF QP layer), loss, optimizer
(clipping + Adam). Stages are forward + backward unless named.

The batches: ``--data synthetic`` (default) draws the synthetic dataset at the demo preset's
frame size; ``--data PATH`` reads a folder of ``attclf generate`` (e.g. ``attclf generate
--preset tiny --episodes 24 --steps 100 --output /tmp/bench-data``) through the same cache
as training.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from dataclasses import replace

import torch
from torch import Tensor

from attclf.policies import POLICY_KINDS, build_policy, policy_inputs
from attclf.policies.backbone import ConvEncoder
from attclf.policies.heads import HeadOutputs
from attclf.policies.policies import PolicyOutput
from attclf.training import PRESETS, TrainConfig, imitation_loss, open_datasets
from attclf.training.batches import WindowCache, loader_batches
from attclf.training.data import in_memory
from attclf.training.loop import train_step
from attclf.training.synthetic import SyntheticConfig
from attclf.training.trainee import Trainee

STAGES = ("data", "cnn", "lstm", "heads", "qp_fwd", "qp_bwd", "loss", "optim")


def bench_config(kind: str, data: str, preset: str = "demo", device: str = "cpu", amp: bool = False) -> TrainConfig:
    """A preset's shapes for ``kind``: demo, 64 x 160 frames with the top 20 rows cropped
    (44 x 160 into the CNN), 8 windows x 8 frames = 64 frames a step; paper, 200 x 320 cropped
    to 140 x 320, 32 windows x 16 frames = 512 frames a step."""
    base = PRESETS[preset]()
    return replace(base, policy=replace(base.policy, kind=kind), data=data, progress=False, device=device, amp=amp,
                   synthetic=SyntheticConfig(episodes=24, episode_len=64, seq_len=base.seq_len,
                                             window_stride=base.seq_len, height=base.policy.backbone.height,
                                             width=base.policy.backbone.width))


def batches(source, cfg: TrainConfig, seed: int):
    """Endless shuffled batches the way :func:`attclf.training.fit` draws them."""
    epoch = 0
    while True:
        gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
        yield from loader_batches(source, cfg.batch_size, shuffle=True, gen=gen, num_workers=cfg.num_workers,
                                  device=cfg.device)
        epoch += 1


def _net(cfg: TrainConfig):
    torch.manual_seed(0)
    net = build_policy(cfg.policy).to(cfg.device).train()
    if cfg.amp and cfg.policy.uses_image:
        net.backbone.encoder.autocast_dtype = torch.bfloat16
    return net, torch.optim.Adam(net.parameters(), lr=cfg.lr)


def _clock(device: str):
    if device == "cuda":
        def clock() -> float:
            torch.cuda.synchronize()
            return time.perf_counter()
        return clock
    return time.perf_counter


def real_step_fps(cfg: TrainConfig, source, steps: int) -> float:
    net, opt = _net(cfg)
    net = Trainee(net)
    it = batches(source, cfg, 0)
    for _ in range(3):
        train_step(net, opt, next(it), cfg)
    frames, t0 = 0, time.perf_counter()
    for _ in range(steps):
        batch = next(it)
        terms = train_step(net, opt, batch, cfg)
        float(terms["loss"])
        frames += batch["valid"].numel()
    return frames / (time.perf_counter() - t0)


def bare_cnn_fps(cfg: TrainConfig, source, steps: int) -> float:
    torch.manual_seed(0)
    enc = ConvEncoder(cfg.policy.backbone).to(cfg.device).train()
    if cfg.amp:
        enc.autocast_dtype = torch.bfloat16
    opt = torch.optim.Adam(enc.parameters(), lr=cfg.lr)
    clock = _clock(cfg.device)
    it = batches(source, cfg, 0)

    def step(image: Tensor) -> None:
        loss = enc(image.flatten(0, 1)).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(3):
        step(next(it)["image"])
    frames, t0 = 0, clock()
    for _ in range(steps):
        image = next(it)["image"]
        step(image)
        frames += image.shape[0] * image.shape[1]
    return frames / (clock() - t0)


def _cut(x: Tensor, cuts: list) -> Tensor:
    """``x`` detached and re-attached as a new leaf; ``cuts`` remembers ``(x, leaf)``."""
    leaf = x.detach().requires_grad_(x.requires_grad)
    cuts.append((x, leaf))
    return leaf


def staged_step(net, opt, batch, cfg: TrainConfig, times: dict[str, float]) -> None:
    """The training step in stages, each timed forward and backward (adds to ``times`` [s])."""
    clock = _clock(cfg.device)
    cuts: dict[str, list] = {k: [] for k in ("cnn", "lstm", "heads", "qp")}
    inner = {"cnn": 0.0, "lstm": 0.0}
    started: dict[str, float] = {}
    hooks = []
    backbone = getattr(net, "backbone", None)
    if backbone is not None:
        def pre(name):
            return lambda mod, args: started.__setitem__(name, clock())

        def post(name):
            def hook(mod, args, out):
                inner[name] += clock() - started[name]
                if isinstance(out, tuple):  # nn.LSTM: (output, (h, c))
                    return (_cut(out[0], cuts[name]), out[1])
                return _cut(out, cuts[name])
            return hook
        for name, mod in (("cnn", backbone.encoder), ("lstm", backbone.lstm)):
            hooks += [mod.register_forward_pre_hook(pre(name)), mod.register_forward_hook(post(name))]
    try:
        inputs = policy_inputs(net.kind, batch["state"], batch.get("image"))
        t0 = clock()
        heads, _ = net.heads(inputs)
        times["heads"] += clock() - t0 - inner["cnn"] - inner["lstm"]
        times["cnn"] += inner["cnn"]
        times["lstm"] += inner["lstm"]
    finally:
        for h in hooks:
            h.remove()
    fields = {f.name: getattr(heads, f.name) for f in dataclasses.fields(heads)}
    cut_heads = HeadOutputs(**{k: _cut(v, cuts["heads"]) if isinstance(v, Tensor) and v.requires_grad else v
                               for k, v in fields.items()})
    t0 = clock()
    u = net.control(cut_heads)
    times["qp_fwd"] += clock() - t0
    u_leaf = _cut(u, cuts["qp"])
    t0 = clock()
    terms = imitation_loss(PolicyOutput(u_leaf, cut_heads, None), batch, cfg.loss, cfg.policy.heads.scaling,
                           cfg.policy.vehicle)
    opt.zero_grad(set_to_none=True)
    terms["loss"].backward()
    times["loss"] += clock() - t0
    for stage in ("qp", "heads", "lstm", "cnn"):
        pairs = [(x, leaf.grad) for x, leaf in cuts[stage] if leaf.grad is not None and x.grad_fn is not None]
        if pairs:
            t0 = clock()
            torch.autograd.backward([x for x, _ in pairs], [g for _, g in pairs])
            times["qp_bwd" if stage == "qp" else stage] += clock() - t0
    t0 = clock()
    if cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
    opt.step()
    times["optim"] += clock() - t0


def breakdown(cfg: TrainConfig, source, steps: int) -> dict[str, float]:
    """Mean milliseconds per step in each stage."""
    net, opt = _net(cfg)
    clock = _clock(cfg.device)
    it = batches(source, cfg, 1)
    times = {k: 0.0 for k in STAGES}
    for i in range(steps + 2):
        if i == 2:
            times = {k: 0.0 for k in STAGES}
        t0 = clock()
        batch = next(it)
        times["data"] += clock() - t0
        staged_step(net, opt, batch, cfg, times)
    return {k: 1e3 * times[k] / steps for k in STAGES}


def _to(source, device: str):
    return source.to(device) if isinstance(source, WindowCache) else source


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="synthetic", help="synthetic, or a folder of `attclf generate`")
    parser.add_argument("--steps", type=int, default=30, help="timed optimizer steps per measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="frame size and batch shape")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--amp", action="store_true", help="the CNN in bfloat16 autocast (CUDA)")
    parser.add_argument("--streamed", action="store_true",
                        help="also time the step on windows read and decoded from the dataset every epoch "
                             "(data_cache_gb = 0)")
    parser.add_argument("--kinds", nargs="+", default=list(POLICY_KINDS), choices=POLICY_KINDS)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    sources = {}
    make = lambda kind: bench_config(kind, args.data, args.preset, args.device, args.amp)  # noqa: E731
    frames = make("v_e2e").batch_size * make("v_e2e").seq_len
    print(f"bench_train: data {args.data}, preset {args.preset}, device {args.device}{' (amp)' if args.amp else ''}, "
          f"{args.steps} steps, {args.threads} thread(s), load average {os.getloadavg()[0]:.2f}; "
          f"stages in ms per step ({frames} frames)")
    head = f"{'policy':<14} {'step fr/s':>9} {'CNN fr/s':>9} {'ratio':>6}  " + " ".join(f"{s:>6}" for s in STAGES)
    if args.streamed:
        head += f" {'streamed':>9} {'ratio':>6}"
    print(head)
    for kind in args.kinds:
        cfg = make(kind)
        key = cfg.policy.uses_image
        if key not in sources:
            train_set, _ = open_datasets(cfg)
            sources[key] = _to(in_memory(train_set, cfg), cfg.device)
        src = sources[key]
        img_cfg = cfg if cfg.policy.uses_image else make("v_e2e")
        if True not in sources:
            sources[True] = _to(in_memory(open_datasets(img_cfg)[0], img_cfg), cfg.device)
        streamed = open_datasets(cfg)[0] if args.streamed else None
        # Alternate the measurements so a change in the machine's load hits all of them.
        real, bare, stream = [], [], []
        for _ in range(2):
            real.append(real_step_fps(cfg, src, args.steps // 2))
            bare.append(bare_cnn_fps(img_cfg, sources[True], args.steps // 2))
            if streamed is not None:
                stream.append(real_step_fps(cfg, streamed, args.steps // 2))
        real_fps, bare_fps = sum(real) / 2, sum(bare) / 2
        ms = breakdown(cfg, src, max(args.steps // 3, 5))
        extra = f" {sum(stream) / 2:9.0f} {sum(stream) / 2 / bare_fps:6.2f}" if stream else ""
        print(f"{kind:<14} {real_fps:9.0f} {bare_fps:9.0f} {real_fps / bare_fps:6.2f}  "
              + " ".join(f"{ms[s]:6.1f}" for s in STAGES) + extra)


if __name__ == "__main__":
    main()
