"""Training curves of ``attclf train`` runs, from their per-epoch history records."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from attclf import atomic

DPI = 120


def plot_training_curves(histories: Mapping[str, list[dict[str, float]]], path: str | Path) -> Path | None:
    """One panel per policy (training and validation loss per epoch, log scale), plus one panel
    comparing the validation control L2 (``val_control``), the one term every policy's loss
    shares. ``histories``: ``{policy kind: one record per epoch}`` (``FitResult.history``,
    ``history.csv``). Returns the saved path, or None if there is no history."""
    if not histories:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kinds = list(histories)
    share = any("val_control" in r for h in histories.values() for r in h)
    n = len(kinds) + int(share)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 3.1 * rows), constrained_layout=True, squeeze=False)
    flat = list(axes.ravel())
    for ax, kind in zip(flat, kinds):
        hist = histories[kind]
        ep = [r["epoch"] for r in hist]
        for key, style in (("train_loss", "o-"), ("val_loss", "s--")):
            pts = [(e, r[key]) for e, r in zip(ep, hist) if key in r]
            if pts:
                ax.plot(*zip(*pts), style, ms=3, label=key.replace("_loss", ""))
        if all(r.get(k, 1.0) > 0 for r in hist for k in ("train_loss", "val_loss")):
            ax.set_yscale("log")
        ax.set_title(kind.replace("_", "-"))
        ax.set_xlabel("epoch")
        ax.set_ylabel("loss")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if share:
        ax = flat[len(kinds)]
        for kind in kinds:
            pts = [(r["epoch"], r["val_control"]) for r in histories[kind] if "val_control" in r]
            if pts:
                ax.plot(*zip(*pts), "o-", ms=3, label=kind.replace("_", "-"))
        ax.set_title("validation control L2 (shared term)")
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in flat[n:]:
        ax.set_visible(False)
    atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=DPI))
    plt.close(fig)
    return path
