"""The attention profile of the paper's Fig. 4a: ``k1, k2, c1`` against the lateral offset d.

Sec. 5.3: far from the centre (large ``|d|``) the att-CLF should pay more attention to ``d``
(larger ``k1``); near it, more to the heading ``mu`` (larger ``k2``, smaller ``c1``).
:func:`attention_profile` runs an att-CLF network over a dataset's windows (the LSTM starting
from zero in every window, as in training) and bins the attention by the true ``|d|`` of each
valid frame; :func:`plot_attention_profile` draws it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from attclf import atomic
from attclf.methods import ATTENTION_KINDS
from attclf.policies.policies import PolicyNet, policy_inputs
from attclf.state import ATTENTION, DATASET


@dataclass
class AttentionProfile:
    """Attention per frame and binned by ``|d|``.

    Attributes:
        d: true lateral offset of every valid frame ``(N,)`` [m].
        values: ``{"k1", "k2", "c1"}`` -> ``(N,)`` per frame.
        bin_edges: ``|d|`` bin edges ``(nb + 1,)`` [m].
        bin_mean: name -> ``(nb,)`` mean per bin (NaN where a bin is empty).
        bin_std: name -> ``(nb,)`` standard deviation per bin.
        bin_count: frames per bin ``(nb,)``.
    """

    d: np.ndarray
    values: dict[str, np.ndarray]
    bin_edges: np.ndarray
    bin_mean: dict[str, np.ndarray]
    bin_std: dict[str, np.ndarray]
    bin_count: np.ndarray

    def summary(self) -> dict[str, list[float]]:
        """Bin centres and per-bin means, JSON-ready."""
        centres = 0.5 * (self.bin_edges[:-1] + self.bin_edges[1:])
        return {"abs_d": centres.round(4).tolist(), "count": self.bin_count.tolist(),
                **{k: np.round(v, 4).tolist() for k, v in self.bin_mean.items()}}


def attention_profile(net: PolicyNet, dataset: Dataset, bins: int = 8, batch_size: int = 16,
                      max_batches: int = 0) -> AttentionProfile:
    """Evaluate ``net``'s attention heads over ``dataset`` (schema of docs/dataset_schema.md)."""
    if net.kind not in ATTENTION_KINDS:
        raise ValueError(f"policy {net.kind!r} has no attention heads")
    ds: list[np.ndarray] = []
    vals: dict[str, list[np.ndarray]] = {k: [] for k in ATTENTION.names}
    net.eval()
    with torch.no_grad():
        for i, batch in enumerate(DataLoader(dataset, batch_size=batch_size, shuffle=False)):
            if max_batches and i >= max_batches:
                break
            heads, _ = net.heads(policy_inputs(net.kind, batch["state"], batch.get("image"), batch.get("obstacles"),
                                               batch.get("obstacle_present")))
            valid = batch["valid"].to(torch.bool)
            ds.append(batch["state"][..., DATASET.index("d")][valid].numpy())
            for k in ATTENTION.names:
                vals[k].append(getattr(heads, k)[valid].float().numpy())
    d = np.concatenate(ds) if ds else np.zeros(0)
    values = {k: np.concatenate(v) if v else np.zeros(0) for k, v in vals.items()}
    if d.size == 0:
        raise ValueError("the dataset has no valid frames")
    edges = np.linspace(0.0, float(np.abs(d).max()) + 1e-9, bins + 1)
    idx = np.clip(np.digitize(np.abs(d), edges) - 1, 0, bins - 1)
    count = np.bincount(idx, minlength=bins)
    mean, std = {}, {}
    for k, v in values.items():
        mean[k] = np.array([v[idx == b].mean() if count[b] else np.nan for b in range(bins)])
        std[k] = np.array([v[idx == b].std() if count[b] else np.nan for b in range(bins)])
    return AttentionProfile(d, values, edges, mean, std, count)


def plot_attention_profile(profile: AttentionProfile, path: str | Path | None = None, title: str | None = None):
    """One panel per attention parameter: frames against ``d`` and the mean per ``|d|`` bin
    (mirrored to both signs). Saves to ``path`` if given; returns the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres = 0.5 * (profile.bin_edges[:-1] + profile.bin_edges[1:])
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2), constrained_layout=True)
    for ax, k in zip(axes, ATTENTION.names):
        ax.scatter(profile.d, profile.values[k], s=2, alpha=0.2, color="0.5", label="frames")
        m, s = profile.bin_mean[k], profile.bin_std[k]
        for sign in (1, -1):
            order = np.argsort(sign * centres)
            ax.plot(sign * centres[order], m[order], color="C0", lw=2, label="mean per |d| bin" if sign > 0 else None)
            ax.fill_between(sign * centres[order], (m - s)[order], (m + s)[order], color="C0", alpha=0.2)
        ax.set_xlabel("lateral offset d [m]")
        ax.set_ylabel({"k1": "k1 [s]", "k2": "k2 [s]", "c1": "c1"}[k])
        ax.set_title(k)
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=120))
        plt.close(fig)
    return fig
