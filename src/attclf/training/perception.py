"""The perception stage: the image policies' encoder and estimate heads trained as a state
estimator before imitation starts.

An :class:`~attclf.policies.AttCLFImage` network of the imitation's policy config is trained on
single frames only through its estimate path: image ``(N, 1, 3, H, W)`` -> CNN -> one LSTM step
from the zero state -> the Gaussian heads of ``d, mu, kappa`` (the sensors stay out of those
heads, ``HeadConfig.sensors_to_estimates=False``). Its batches mix perception frames
(:mod:`attclf.data.perception`, poses drawn across the road) with frames of the expert data's
training split, and (optionally) windows of consecutive expert frames, so the LSTM's recurrence
is trained for the windows imitation feeds it.

Loss, in standardized units (the spread of the training frames):

* the means: L2, ``mean_j ((y_j - m_j) / sigma_j)^2`` over ``d, mu, kappa``;
* the variances, after ``variance_from`` of the steps: the Gaussian NLL around the *detached*
  mean (Kendall & Gal 2017 with the mean's gradient removed, the ``beta = 1`` end of Seitzer et
  al. 2022's beta-NLL). A Gaussian head computes mean and log-variance from the same hidden
  layers, so detaching the mean alone still lets the NLL move the mean through those layers
  and the backbone (``variance_grad="shared"``); by default (``"output"``) the NLL reaches
  only the log-variance's output weights, and fitting the variance never pulls on the mean.

Adam with cosine learning-rate decay to ``lr_final`` (a constant rate leaves a checkpoint drift
of several cm in d). The result, ``perception.pt``, initialises every image policy of a seed
(:func:`attclf.training.perception_init.load_perception`): the backbone (CNN + LSTM) of all of
them, V-E2E included, and the estimate heads of those that have them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal, cast

import torch
from torch import Tensor

from attclf.data.perception import FrameSet, load_frames
from attclf.policies.backbone import CNNLSTM
from attclf.policies.heads import MultiHeadMLP
from attclf.policies.policies import PolicyConfig, PolicyNet, build_policy
from attclf.training.perception_batches import TARGETS, frame_sampler, sample, window_starts


@dataclass(frozen=True)
class PerceptionConfig:
    """One perception stage.

    Attributes:
        frames: perception-frames folder (``attclf generate --kind perception``); empty: the
            expert frames alone.
        data: the expert dataset folder; its ``train`` split's frames join the batches (empty:
            the perception frames alone).
        output: where ``perception.pt`` and ``perception.json`` go.
        policy: the image policies' config (backbone, heads, scaling); the network is built as
            ``att_clf_image`` of it.
        steps: Adam steps.
        batch_size: single frames per step.
        expert_share: share of each batch's single frames drawn from the expert frames.
        unmarked_share: share of the perception frames' draws taken from roads whose scene
            draws no lane line (:func:`attclf.data.perception.lane_visibility`); 0 keeps their
            share in the frames (12 of the demo's 482 training roads). They are rare, and where the shoulder
            differs from the asphalt the road edge is still in the image; a larger share trains
            that cue (the test split is untouched).
        edgeless_share: share of the perception frames' draws taken from roads whose scene
            draws no edge lines (:func:`attclf.data.perception.lane_visibility`'s
            ``edge_line``; 79 of the demo's 482 training roads); 0 keeps their share. Such roads
            show the lane's outer edge only as the asphalt's edge and read coarsest
            (docs/policies.md). At most one of the two shares is set.
        windows: windows of ``seq_len`` consecutive expert frames per step (0: none), trained
            through the LSTM from the zero state like imitation's.
        seq_len: frames per window.
        window_weight: weight of the windows' loss against the single frames' (1: equal).
        window_encoder_grad: the windows' loss trains the CNN too; ``False``: their frames
            pass the CNN without gradient (the CNN's backward pass is about two thirds of a
            frame's cost, so a step of 16 frames and two 16-frame windows costs about half),
            and the windows train the LSTM's recurrence and the heads on the CNN's features.
        windows_from: share of the steps after which the windows join the batches.
        lr: Adam's initial learning rate.
        lr_final: learning rate at the last step (cosine decay from ``lr``).
        variance_from: share of the steps after which the variance NLL joins the loss.
        variance_grad: where the NLL's gradient goes: ``"shared"``, through the log-variance
            into everything before it (the head's hidden layers, which the mean shares, and the
            backbone); ``"output"``, into the log-variance's output weights alone (the head's
            last hidden layer detached), so fitting the variance leaves the mean untouched.
        weight_decay: Adam weight decay.
        grad_clip: largest gradient norm (0: none).
        seed: initialisation and sampling seed.
        restarts: networks trained from different seeds (``seed``, ``seed + 1000``, ...);
            the one whose validation score (the expert data's validation split, RMSE of d, mu,
            kappa in units of the training frames' spread, summed in squares) is lowest is
            kept. Some seeds' stages err by a bias on the expert drives, and the validation
            split shows which (docs/policies.md); the test split stays unseen. Costs
            ``restarts`` times the steps at most (see ``accept_d``).
        accept_d: a try whose validation RMSE of d [m] (single frames) is at most this ends the
            restarts early and is kept: the weak stages miss it by far (0.077-0.104 m against 0.039-0.044 m
            on the study's seeds, docs/policies.md), so the seeds that need no second network
            pay for none. 0: every one of ``restarts`` is trained.
        threads: torch CPU threads.
    """

    frames: str = ""
    data: str = "data/demo"
    output: str = "runs/perception"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    steps: int = 1200
    batch_size: int = 64
    expert_share: float = 0.25
    unmarked_share: float = 0.0
    edgeless_share: float = 0.0
    windows: int = 0
    seq_len: int = 8
    window_weight: float = 1.0
    window_encoder_grad: bool = True
    windows_from: float = 0.0
    lr: float = 1e-3
    lr_final: float = 0.0
    variance_from: float = 0.5
    variance_grad: Literal["shared", "output"] = "output"
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    seed: int = 0
    restarts: int = 1
    accept_d: float = 0.0
    threads: int = 1

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "seq_len", "restarts", "threads"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"PerceptionConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not (isinstance(self.windows, int) and self.windows >= 0):
            raise ValueError(f"PerceptionConfig.windows must be an integer >= 0, got {self.windows!r}")
        if not 0.0 <= self.expert_share <= 1.0:
            raise ValueError(f"PerceptionConfig.expert_share must be in [0, 1], got {self.expert_share!r}")
        if not 0.0 <= self.unmarked_share < 1.0:
            raise ValueError(f"PerceptionConfig.unmarked_share must be in [0, 1), got {self.unmarked_share!r}")
        if not 0.0 <= self.edgeless_share < 1.0:
            raise ValueError(f"PerceptionConfig.edgeless_share must be in [0, 1), got {self.edgeless_share!r}")
        if self.unmarked_share and self.edgeless_share:
            raise ValueError("PerceptionConfig: set unmarked_share or edgeless_share, not both")
        if not self.frames and self.expert_share < 1.0:
            raise ValueError("PerceptionConfig: without perception frames, expert_share must be 1")
        if not self.data and (self.expert_share > 0.0 or self.windows):
            raise ValueError("PerceptionConfig: without expert data, expert_share and windows must be 0")
        if not (self.frames or self.data):
            raise ValueError("PerceptionConfig needs perception frames, expert data, or both")
        if not (math.isfinite(self.accept_d) and self.accept_d >= 0):
            raise ValueError(f"PerceptionConfig.accept_d must be a finite RMSE >= 0 [m], got {self.accept_d!r}")
        if not (math.isfinite(self.window_weight) and self.window_weight >= 0):
            raise ValueError(f"PerceptionConfig.window_weight must be >= 0, got {self.window_weight!r}")
        if not (0.0 <= self.windows_from < 1.0):
            raise ValueError(f"PerceptionConfig.windows_from must be in [0, 1), got {self.windows_from!r}")
        if self.variance_grad not in ("shared", "output"):
            raise ValueError(f"PerceptionConfig.variance_grad must be 'shared' or 'output', got {self.variance_grad!r}")
        if not (0.0 <= self.variance_from <= 1.0):
            raise ValueError(f"PerceptionConfig.variance_from must be in [0, 1], got {self.variance_from!r}")
        if not (math.isfinite(self.lr) and self.lr > 0 and 0 <= self.lr_final <= self.lr):
            raise ValueError(f"PerceptionConfig needs lr > 0 and 0 <= lr_final <= lr, got {self.lr!r}, "
                             f"{self.lr_final!r}")
        if not self.policy.uses_image:
            raise ValueError("PerceptionConfig.policy must be an image policy's config")
        if self.policy.heads.sensors_to_estimates:
            raise ValueError("PerceptionConfig: the estimate heads must not see the sensors "
                             "(policy.heads.sensors_to_estimates=False), or single frames teach them nothing")


def estimator(cfg: PerceptionConfig) -> PolicyNet:
    """The network the stage trains: ``att_clf_image`` of ``cfg.policy`` (seeded by ``cfg.seed``)."""
    from dataclasses import replace

    torch.manual_seed(cfg.seed)
    return build_policy(replace(cfg.policy, kind="att_clf_image"))


def estimates(net: PolicyNet, image: Tensor, detach_variance: bool = False, encoder_grad: bool = True
              ) -> tuple[Tensor, Tensor]:
    """``(mean, logvar)`` ``(B, T, 3)`` of ``d, mu, kappa`` [m, rad, 1/m] from ``image (B, T, 3, H, W)``
    through ``net``'s estimate path (LSTM from the zero state; sensors unused by those heads),
    the values of ``net.heads``. ``detach_variance``: the log-variance's gradient reaches its
    output weights alone (the heads' last hidden layer enters it detached). ``encoder_grad=False``:
    the CNN runs without gradient (a forward pass is about a third of a forward and backward
    pass), so the loss trains the LSTM and the heads alone; the values are the same."""
    sensors = torch.zeros(*image.shape[:2], 2, dtype=torch.float32, device=image.device)
    backbone = cast(CNNLSTM, net.backbone)
    if encoder_grad:
        feats, _ = backbone(image)
    else:
        B, T = image.shape[:2]
        with torch.no_grad():
            cnn = backbone.encoder(image.reshape(B * T, *image.shape[2:]))
        feats = backbone.lstm_step(cnn)[0] if T == 1 else backbone.lstm(cnn.reshape(B, T, -1))[0]
    mlp = cast(MultiHeadMLP, net.mlp)
    x = torch.cat((feats, net._standardized_sensors(sensors)), dim=-1)
    if detach_variance:
        hidden = mlp.last_hidden(x)
        raw_mean, raw_var = mlp.output(hidden), mlp.output(hidden.detach())
        # Column 1 of a Gaussian head is its log-variance (heads.gaussian).
        raw = torch.cat((raw_mean[..., :1], raw_var[..., 1:2], raw_mean[..., 2:]), -1)
    else:
        raw = mlp.packed(x)
    h = net._decode(raw, *sensors.unbind(-1))
    if h.d_mean is None or h.mu_mean is None or h.kappa_mean is None or h.d_logvar is None \
            or h.mu_logvar is None or h.kappa_logvar is None:
        raise ValueError(f"policy {net.kind!r} has no Gaussian state heads")
    mean = torch.stack([h.d_mean, h.mu_mean, h.kappa_mean], -1)
    logvar = torch.stack([h.d_logvar, h.mu_logvar, h.kappa_logvar], -1)
    return mean, logvar


def perception_loss(mean: Tensor, logvar: Tensor, target: Tensor, spread: Tensor, variance: bool
                    ) -> dict[str, Tensor]:
    """``mean_l2`` (standardized L2 of the means), ``nll`` (detached-mean Gaussian NLL, in the
    same units) and their sum ``loss`` (the NLL only with ``variance``); inputs ``(..., 3)``."""
    r = (target - mean) / spread
    mean_l2 = (r**2).mean()
    s = logvar - 2 * torch.log(spread)
    nll = (0.5 * (torch.exp(-s) * ((target - mean.detach()) / spread) ** 2 + s)).mean()
    return {"mean_l2": mean_l2, "nll": nll, "loss": mean_l2 + nll if variance else mean_l2}


def train_perception(cfg: PerceptionConfig) -> dict:
    """Run the stage; writes ``<output>/perception.pt`` (the estimator's weights and config)
    and returns (and writes to ``perception.json``) its record: losses, the validation
    scores of the expert data (single frames), wall time."""
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: PerceptionConfig) -> dict:
    import json

    t0 = time.perf_counter()
    expert = load_frames(cfg.data, "train") if cfg.data else None
    frames = load_frames(cfg.frames, "train") if cfg.frames else None
    load_s = time.perf_counter() - t0
    from attclf.training.perception_scores import score

    # The expert data's validation split when there is one (what imitation validates on).
    val = load_frames(cfg.data or cfg.frames, "val")
    tried = []
    for r in range(cfg.restarts):
        run = replace(cfg, seed=cfg.seed + RESTART_STRIDE * r, restarts=1, accept_d=0.0)
        net, record, history = fit(run, frames, expert)
        scores = score(net, val)
        tried.append((validation_loss(scores, record["spread"]), run, net, record, history, scores))
        if scores["all"]["d"] <= cfg.accept_d:  # accepted: kept, even where an earlier score is lower
            kept = tried[-1]
            break
    else:
        kept = min(tried, key=lambda t: t[0])
    _, run, net, record, history, scores = kept
    record = {**record, "load_s": round(load_s, 1), "val_expert": scores, "seed": run.seed,
              "restarts": [{"seed": t[1].seed, "val_loss": round(t[0], 6), "val_d": t[5]["all"]["d"]} for t in tried]}
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    save_perception(out / "perception.pt", net, run, record)
    (out / "perception.json").write_text(json.dumps({**record, "history": history}, indent=2))
    return record


RESTART_STRIDE = 1000  # seed step between restarts: restart r of seed k trains seed k + 1000 r


def validation_loss(scores: dict, spread: list[float]) -> float:
    """Standardized validation error of a stage: the sum over d, mu, kappa of (RMSE / spread)^2,
    from :func:`attclf.training.perception_scores.score` and the record's ``spread``."""
    return float(sum((scores["all"][q] / max(float(sp), 1e-12)) ** 2 for q, sp in zip(("d", "mu", "kappa"), spread)))


def fit(cfg: PerceptionConfig, frames: FrameSet | None, expert: FrameSet | None
        ) -> tuple[PolicyNet, dict, list[dict]]:
    """Train the estimator on frames in memory: ``frames`` (perception frames) and ``expert``
    (the expert data's training frames), as ``cfg`` says; returns the network (in eval mode),
    its record (steps, frame counts, spread, last losses, wall time) and the loss history."""
    if (frames is None) != (not cfg.frames) or (expert is None) != (not cfg.data):
        raise ValueError("fit: pass the frame sets the config names (frames, data), and only those")
    starts = window_starts(expert, cfg.seq_len) if cfg.windows and expert is not None else torch.zeros(0, dtype=torch.int64)
    pool = FrameSet.concat([x for x in (frames, expert) if x is not None])
    spread = pool.state[:, TARGETS].to(torch.float64).std(0).clamp(min=1e-6).to(torch.float32)
    net = estimator(cfg)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + 17)
    n_expert = round(cfg.batch_size * cfg.expert_share) if frames is not None else cfg.batch_size
    n_expert = n_expert if expert is not None else 0
    n_frames = cfg.batch_size - n_expert
    draw = frame_sampler(frames, cfg.unmarked_share, cfg.edgeless_share) if frames is not None else None
    history: list[dict] = []
    t1 = time.perf_counter()
    for step in range(cfg.steps):
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * step / cfg.steps))
        for g in opt.param_groups:
            g["lr"] = lr
        parts = []
        if n_frames and draw is not None:
            parts.append(draw(n_frames, gen))
        if n_expert and expert is not None:
            parts.append(sample(expert, n_expert, gen))
        image = torch.cat([p[0] for p in parts])[:, None]
        target = torch.cat([p[1] for p in parts])[:, None]
        variance = step >= cfg.variance_from * cfg.steps
        mean, logvar = estimates(net, image, cfg.variance_grad == "output")
        terms = perception_loss(mean, logvar, target, spread, variance)
        loss = terms["loss"]
        if len(starts) and expert is not None and step >= cfg.windows_from * cfg.steps:
            rows = starts[torch.randint(len(starts), (cfg.windows,), generator=gen)][:, None] + torch.arange(cfg.seq_len)
            wm, wl = estimates(net, expert.image[rows], cfg.variance_grad == "output", cfg.window_encoder_grad)
            w_terms = perception_loss(wm, wl, expert.state[rows][..., TARGETS], spread, variance)
            loss = loss + cfg.window_weight * w_terms["loss"]
        if not torch.isfinite(loss):
            from attclf.training.config import TrainingError

            raise TrainingError(f"perception stage: non-finite loss at step {step + 1}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        if (step + 1) % 50 == 0 or step in (0, cfg.steps - 1):
            history.append({"step": step + 1, "lr": lr, **{k: float(v.detach()) for k, v in terms.items()}})
    net.eval()
    record = {"steps": cfg.steps, "train_s": round(time.perf_counter() - t1, 1),
              "frames": len(frames) if frames is not None else 0,
              "expert_frames": len(expert) if expert is not None else 0,
              "spread": spread.tolist(), "final": history[-1]}
    return net, record, history


def save_perception(path: str | Path, net: PolicyNet, cfg: PerceptionConfig, record: dict | None = None) -> None:
    """Write ``perception.pt`` (through a temporary file, so a crash leaves no half file):
    ``{"model": net's state dict, "config": asdict(cfg), "record": record}``; it loads with
    :func:`attclf.training.perception_init.load_perception` (into a policy) or :func:`attclf.policies.modular.load_perception_net`."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": net.state_dict(), "config": asdict(cfg), "record": record or {}}, tmp)
    tmp.replace(path)


# ---------------------------------------------------------------------------------- presets


def demo_preset(policy: PolicyConfig, **fields) -> PerceptionConfig:
    """The demo's stage: 10,000 steps of 16 single frames (a quarter of them the expert's) and
    two 16-frame expert windows at 1e-3, cosine-decayed to 0, the variance fitted in its output
    weights after half the steps; the windows' frames pass the CNN without gradient
    (``window_encoder_grad=False``), which nearly halves a step's cost (32-36 ms on two cores) and
    keeps ``make demo`` within 12 minutes. The step count is what the estimate's accuracy
    follows most at this scale; the windows train the LSTM's recurrence that imitation and the
    closed loop use, and 16-frame windows drift less over whole episodes than 8-frame ones
    (docs/policies.md, "The perception stage", has the measured variants). ``steps=1500,
    batch_size=64, seq_len=8, variance_grad="shared"`` is the stage of the from-scratch-like
    recipe those variants start from. ``fields`` replace any of these."""
    return PerceptionConfig(**{"policy": policy, "steps": 10_000, "batch_size": 16, "expert_share": 0.25, "windows": 2,
                               "seq_len": 16, "window_encoder_grad": False, **fields})


def paper_preset(policy: PolicyConfig, **fields) -> PerceptionConfig:
    """The paper preset's stage: 20,000 steps of 64 frames at 200 x 320 (hours on a CPU)."""
    return PerceptionConfig(**{"policy": policy, "steps": 20_000, "batch_size": 64, "expert_share": 0.25, **fields})


def tiny_preset(policy: PolicyConfig, **fields) -> PerceptionConfig:
    """Two steps of four frames (smoke runs)."""
    return PerceptionConfig(**{"policy": policy, "steps": 2, "batch_size": 4, "expert_share": 0.5, **fields})


PRESETS = {"demo": demo_preset, "paper": paper_preset, "tiny": tiny_preset}
