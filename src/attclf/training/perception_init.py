"""Image policies started from a perception stage (:mod:`attclf.training.perception`): the
stage's backbone and estimate heads copied into a policy, and kept fixed through imitation."""

from __future__ import annotations

from pathlib import Path
from typing import cast

import torch

from attclf.policies.checkpoint import read_torch_file
from attclf.policies.heads import MultiHeadMLP
from attclf.policies.policies import PolicyNet, build_policy
from attclf.state import ESTIMATE

#: Heads :func:`load_perception` copies into a policy (where the policy has them).
PERCEIVED_HEADS = ESTIMATE.names


def load_perception(net: PolicyNet, path: str | Path) -> list[str]:
    """Initialise image policy ``net`` from the stage's ``perception.pt``: its backbone (CNN +
    LSTM) entirely, and its estimate heads (:data:`PERCEIVED_HEADS`) where it has them.
    Returns the heads copied. Raises ``ValueError`` when the estimator's shapes differ from
    the policy's (another backbone or head config)."""
    from dataclasses import replace

    saved = read_torch_file(Path(path), "perception checkpoint")
    src = build_policy(replace(net.config, kind="att_clf_image"))
    try:
        src.load_state_dict(saved["model"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: the estimator does not fit the policy's config ({exc})") from None
    cast(torch.nn.Module, net.backbone).load_state_dict(cast(torch.nn.Module, src.backbone).state_dict())
    dst_mlp, src_mlp = cast(MultiHeadMLP, net.mlp), cast(MultiHeadMLP, src.mlp)
    copied = [h for h in PERCEIVED_HEADS if h in dst_mlp.names]
    for h in copied:
        copy_head(src_mlp, dst_mlp, h)
    return copied


def freeze_perceived(net: PolicyNet) -> list[str]:
    """Keep what a perception stage gives image policy ``net`` fixed under any optimizer
    without weight decay: where ``net`` has estimate heads (:data:`PERCEIVED_HEADS`), its
    backbone stops taking gradients and those heads' slices of the packed head weights get
    zero gradients (Adam then never moves them). Returns the heads frozen (none for V-E2E,
    whose backbone stays trainable)."""
    mlp = cast(MultiHeadMLP, net.mlp)
    frozen = [h for h in PERCEIVED_HEADS if h in mlp.names]
    if not frozen:
        return []
    cast(torch.nn.Module, net.backbone).requires_grad_(False)
    keep = torch.ones(len(mlp.names))
    keep[[mlp.names.index(h) for h in frozen]] = 0.0
    h0 = mlp.hidden[0]
    first = keep.repeat_interleave(h0)
    mlp.first.weight.register_hook(lambda g: g * first.to(g)[:, None])
    mlp.first.bias.register_hook(lambda g: g * first.to(g))
    for p in (*mlp.weights, *mlp.biases):
        p.register_hook(lambda g: g * keep.to(g).view(-1, 1, 1))
    return frozen


@torch.no_grad()
def copy_head(src: MultiHeadMLP, dst: MultiHeadMLP, name: str) -> None:
    """Copy head ``name``'s weights from ``src`` into ``dst`` (same input and hidden sizes)."""
    i, j = src.names.index(name), dst.names.index(name)
    h0 = dst.hidden[0]
    if src.hidden != dst.hidden or src.first.weight.shape[1] != dst.first.weight.shape[1]:
        raise ValueError(f"head {name!r}: hidden sizes {src.hidden} / {dst.hidden} or inputs differ")
    dst.first.weight[j * h0:(j + 1) * h0] = src.first.weight[i * h0:(i + 1) * h0]
    dst.first.bias[j * h0:(j + 1) * h0] = src.first.bias[i * h0:(i + 1) * h0]
    size = dst.sizes[j]
    last = len(dst.weights) - 1
    for layer, (ws, bs, wd, bd) in enumerate(zip(src.weights, src.biases, dst.weights, dst.biases)):
        if layer < last:
            wd[j] = ws[i]
            bd[j] = bs[i]
        else:
            wd[j, :, :size] = ws[i, :, :size]
            bd[j, :, :size] = bs[i, :, :size]
