"""Figures of the report (matplotlib, Agg): deviation curves (Fig. 3 right), the robustness
bars (Table 2 / Fig. 6); the training curves are :mod:`attclf.training.curves`. Each returns the saved path, or None when the data
for it is absent, so a partial run gives a partial report instead of an error.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

import numpy as np

from attclf import atomic
from attclf.evaluation import metrics
from attclf.methods import COMPARISON_NAMES, ROBUSTNESS_NAMES, label, observation

DPI = 120


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _style(name: str) -> dict[str, Any]:
    """Same colour per method in every figure; dashed for state-based, solid for image-based."""
    names = COMPARISON_NAMES
    i = names.index(name) if name in names else len(names) + zlib.crc32(name.encode()) % 3
    obs = observation(name) or "image"
    return {"color": f"C{i % 10}", "linestyle": "--" if obs == "state" else "-"}


def _curve(ctrl: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    curve = ctrl.get("deviation_curve") or {}
    try:
        lam = np.asarray(curve["lambda_m"], dtype=float)
        p = np.asarray(curve["p"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None
    if lam.ndim != 1 or lam.shape != p.shape or lam.size < 2:
        return None
    return lam, p


def deviation_auc(ctrl: dict[str, Any]) -> float | None:
    """``deviation_auc`` as recorded, else the area under the recorded curve divided by its
    lambda range (the definition of docs/evaluation.md: in [0, 1], 1 = always on the centre line)."""
    auc = ctrl.get("deviation_auc")
    if isinstance(auc, (int, float)) and not isinstance(auc, bool) and np.isfinite(auc):
        return float(auc)
    c = _curve(ctrl)
    if c is None or c[0][-1] <= c[0][0]:
        return None
    return metrics.deviation_auc(c[0], c[1])


def plot_deviation_curves(controllers: dict[str, dict[str, Any]], path: Path) -> Path | None:
    """P(|d| < lambda) against lambda for every controller with a recorded curve, the area
    under it in the legend (the paper's Fig. 3 right). None if no controller has a curve."""
    order = [*COMPARISON_NAMES, *(n for n in controllers if n not in COMPARISON_NAMES)]
    curves = [(n, c) for n in order if n in controllers and (c := _curve(controllers[n])) is not None]
    if not curves:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), constrained_layout=True)
    for name, (lam, p) in curves:
        auc = deviation_auc(controllers[name])
        ax.plot(lam, p, lw=2, label=f"{label(name)} (AUC {auc:.3f})" if auc is not None else label(name),
                **_style(name))
    ax.set_xlabel(r"threshold $\lambda$ [m]")
    ax.set_ylabel(r"$P(|d| < \lambda)$")
    ax.set_ylim(0, 1.02)
    # Good controllers saturate within centimetres; cut the flat tail where every curve has
    # reached 0.995 (never below 0.5 m) so the differences stay visible.
    lam_max = max(float(lam[-1]) for _, (lam, _) in curves)
    reach = [float(lam[np.argmax(p >= 0.995)]) if (p >= 0.995).any() else float(lam[-1]) for _, (lam, p) in curves]
    ax.set_xlim(0, min(lam_max, max(0.5, np.ceil(max(reach) / 0.25) * 0.25)))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("Deviation from the lane centre (AUC: area / range of $\\lambda$; larger is better)", fontsize=10)
    atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=DPI))
    plt.close(fig)
    return path


def _value(ctrl: dict[str, Any] | None, key: str, sub: str | None = None) -> float:
    src = (ctrl or {}).get(sub) or {} if sub else (ctrl or {})
    v = src.get(key) if isinstance(src, dict) else None
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) else np.nan


def plot_robustness(normal: dict[str, dict[str, Any]], glare: dict[str, dict[str, Any]], path: Path) -> Path | None:
    """Grouped bars (normal vs sun glare) of interventions per episode, mean deviation and
    steering total variation for V-E2E and att-CLF (image) without / with UP. None if neither
    scenario has any of these controllers."""
    names = list(ROBUSTNESS_NAMES)
    if not any(n in normal or n in glare for n in names):
        return None
    panels = [("interventions_per_episode", None, "interventions / episode"),
              ("mean_deviation_m", None, "mean deviation [m]"),
              ("steering_tv", "smoothness", "steering total variation [rad]")]
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6), constrained_layout=True)
    x = np.arange(len(names))
    w = 0.38
    for ax, (key, sub, ylabel) in zip(axes, panels):
        for k, (scen, ctrls, hatch) in enumerate((("normal", normal, ""), ("sun glare", glare, "//"))):
            vals = np.array([_value(ctrls.get(n), key, sub) for n in names])
            bars = ax.bar(x + (k - 0.5) * w, np.nan_to_num(vals), w, label=scen, hatch=hatch,
                          color=[_style(n)["color"] for n in names], alpha=0.55 if k else 0.95,
                          edgecolor="black", linewidth=0.6)
            for b, v in zip(bars, vals):
                # An absent number must not read as a measured zero.
                ax.annotate("n/a" if np.isnan(v) else f"{v:.2f}", (b.get_x() + b.get_width() / 2, b.get_height()),
                            ha="center", va="bottom", fontsize=7, xytext=(0, 1), textcoords="offset points")
        ax.set_xticks(x, [label(n).replace(" + UP", "\n+ UP") for n in names], fontsize=8)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
        ax.margins(y=0.15)
    axes[0].legend(fontsize=8)
    fig.suptitle("Robustness: normal vs sun-glare scenes (plain bars: normal, hatched: glare)", fontsize=10)
    atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=DPI))
    plt.close(fig)
    return path
