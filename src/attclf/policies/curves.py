"""Training curves of one or more runs of ``attclf train`` (from their ``metrics.jsonl``)."""

from __future__ import annotations

import json
from pathlib import Path


def read_metrics(run: str | Path) -> tuple[list[dict], list[dict]]:
    """``(step records, epoch records)`` of a run folder."""
    steps, epochs = [], []
    for line in (Path(run) / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        (epochs if rec["kind"] == "epoch" else steps).append(rec)
    return steps, epochs


def plot_training_curves(runs: dict[str, str | Path], path: str | Path | None = None):
    """Left: training loss per logged step; right: validation control loss per epoch, one line
    per run (``{label: run folder}``). The total losses of different policies have different
    terms, so the right panel compares the one term they share: the control L2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5), constrained_layout=True)
    for i, (label, run) in enumerate(runs.items()):
        steps, epochs = read_metrics(run)
        a.plot([r["step"] for r in steps], [r["control"] for r in steps], color=f"C{i}", alpha=0.8, label=label)
        b.plot([r["epoch"] for r in epochs], [r["val_control"] for r in epochs], "o-", color=f"C{i}", label=label)
        b.plot([r["epoch"] for r in epochs], [r["train_control"] for r in epochs], "x--", color=f"C{i}", alpha=0.5)
    a.set_xlabel("optimizer step")
    a.set_ylabel("training control L2 (normalized)")
    a.set_yscale("log")
    b.set_xlabel("epoch")
    b.set_ylabel("control L2: validation (o), training (x)")
    b.set_yscale("log")
    a.legend(fontsize=8)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig
