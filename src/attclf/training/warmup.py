"""The CNN warm-up before the windowed training: single frames -> the state the QP needs."""

from __future__ import annotations

import time

import torch
from torch import nn

from attclf.policies.backbone import ConvEncoder
from attclf.policies.policies import PolicyNet, image_encoder
from attclf.state import DATASET, ESTIMATE
from attclf.training.batches import Windows, loader_batches
from attclf.training.config import TrainConfig
from attclf.training.distributed import Ranks, loss_weight, wrap


class _Probe(nn.Module):
    """The policy's CNN and a throw-away linear layer: ``image (N, 3, H, W) -> (N, 3)``."""

    def __init__(self, encoder: ConvEncoder, out: int) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = nn.Linear(encoder.out_dim, out)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(image))


# Columns of the dataset's state the warm-up regresses: d [m], mu [rad], kappa [1/m].
_TARGETS = DATASET.take(ESTIMATE)


def warm_up(net: PolicyNet, train_set: Windows, cfg: TrainConfig, ranks: Ranks = Ranks()
            ) -> dict[str, float]:
    """``cfg.warmup_steps`` Adam steps at ``cfg.lr`` (3e-3 measured no better on the demo data)
    on the CNN of ``net`` alone: single frames ``(N, 3, H, W)`` -> ``(d, mu, kappa)``, the
    state the CLF needs, through a throw-away linear layer, L2 in units of the data's spread
    (``cfg.loss.mean_scale``, else the heads' scaling). Returns the first and the last step's
    loss, the wall time [s] and the steps run."""
    encoder = image_encoder(net)
    device = next(encoder.parameters()).device
    probe = _Probe(encoder, len(_TARGETS)).to(device)
    model = wrap(probe, ranks)
    sc = cfg.policy.heads.scaling
    spread = cfg.loss.mean_scale if cfg.loss.mean_scale is not None else (sc.d[1], sc.mu[1], sc.kappa[1])
    scale = torch.tensor(spread, dtype=torch.float32, device=device)
    opt = torch.optim.Adam(probe.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 - 1)
    t0, step, loss, first = time.perf_counter(), 0, float("nan"), float("nan")
    probe.train()
    while step < cfg.warmup_steps:
        for batch in loader_batches(train_set, cfg.batch_size, shuffle=True, gen=gen, num_workers=cfg.num_workers,
                                    device=device, ranks=ranks):
            if step >= cfg.warmup_steps:
                break
            # Every other frame: neighbours in a window look almost alike, and this halves
            # the CNN's cost per step.
            image = batch["image"][:, ::2].flatten(0, 1)
            target = batch["state"][:, ::2, _TARGETS].flatten(0, 1).to(torch.float32) / scale
            ok = torch.isfinite(target).all(-1)
            err = (model(image) - torch.where(ok[:, None], target, 0.0)) ** 2
            terms = torch.where(ok, err.mean(-1), 0.0).sum() / ok.sum().clamp(min=1)
            weight = loss_weight(ok, ranks)
            opt.zero_grad(set_to_none=True)
            (terms * weight).backward()
            opt.step()
            terms = terms.detach() * weight / ranks.world
            if ranks.distributed:
                torch.distributed.all_reduce(terms)
            step, loss = step + 1, float(terms)
            if step == 1:
                first = loss
    return {"first_loss": first, "loss": loss, "seconds": time.perf_counter() - t0, "steps": step}
