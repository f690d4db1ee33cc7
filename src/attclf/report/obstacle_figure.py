"""The top view of trajectories around obstacles (``obstacle_tracks.png``), in the road's
curvilinear frame: arc length ``s`` [m] along, lateral offset ``d`` [m] across (the lane's
centre line at ``d = 0``, its edges at ``d = ±w/2``; the road's curvature is not drawn, so the
picture is the road straightened out, and ``d`` is stretched to be readable).

Per obstacle: its box ``(s_o ± half_length, d_o ± half_width)``; the grown box the car's centre
must stay out of (the box grown by the car's half-size and the margin, :class:`attclf.clf.barrier.Footprint`);
and the barrier's boundary ``b = 0`` (docs/obstacles.md: the superellipse of the footprint's power
through the grown box's corners, :func:`attclf.clf.barrier.inflate`). A heading-aware barrier's
lateral half-extent grows with the heading error ``mu``; the figure draws it at ``mu = 0``. Per controller its path of the car's centre; a cross where a
collision ended it, open circles where its barrier was infeasible (the least-violating control),
small diamonds where an intervention put the car back in the lane (the path is cut there).
The data is :func:`attclf.experiments.obstacle_tracks.episode_tracks`'s (``obstacle_tracks.json``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from attclf import atomic
from attclf.clf.barrier import POWER, Footprint, inflate
from attclf.methods import label
from attclf.report.figures import DPI, _plt, _style

#: Arc length shown before the first and after the last obstacle [m].
PAD_M = 25.0
#: Points of each drawn barrier boundary.
BOUNDARY_POINTS = 200
# One colour per row of the obstacle suite, those of the other figures where a method is in both.
_COLOURS = {"nmpc": "C0", "clf": "C1", "cbf-clf": "C2", "v-e2e": "C3", "att-clf-cbf-state": "C4",
            "att-clf-cbf-image": "C6", "att-clf-cbf-image+oracle": "C9"}


def _look(name: str) -> dict[str, Any]:
    """The line style of a controller: the report's, with a colour of its own per obstacle row."""
    look = _style(name)
    return {**look, "color": _COLOURS[name]} if name in _COLOURS else look


def boundary(row: np.ndarray, n: int = BOUNDARY_POINTS, power: int = POWER) -> tuple[np.ndarray, np.ndarray]:
    """``(s, d)`` on the level set ``b = 0`` of one barrier row ``(s_o, d_o, a_s, a_d)``:
    ``|(s - s_o)/a_s|^p + |(d - d_o)/a_d|^p = 1`` with ``p = power``, ``n`` points."""
    t = np.linspace(0.0, 2 * np.pi, n)
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / power
    return row[0] + row[2] * np.sign(c) * np.abs(c) ** e, row[1] + row[3] * np.sign(s) * np.abs(s) ** e


def barrier_rows(truths: np.ndarray, fp: Footprint) -> tuple[np.ndarray, np.ndarray]:
    """The grown boxes ``(K, 4)`` and the barrier rows ``(K, 4)`` (both ``(s_o, d_o, a_s, a_d)``
    [m]) of obstacle truths ``(K, 4)`` at heading error ``mu = 0``: a heading-aware barrier adds
    the turned car's share ``half_width cos 0 + half_length sqrt(0 + eps^2)`` to ``a_d``
    (:class:`attclf.clf.footprint.BarrierShape`); the grown box is the row without the scales
    that put the superellipse through its corners."""
    rows = np.array(inflate(truths, fp), dtype=np.float64).reshape(-1, 4)
    shape = fp.shape
    if shape.eps is not None:
        rows[:, 3] += shape.half_width + shape.half_length * shape.eps
    k_s, k_d = fp.scales
    return rows / np.array([1.0, 1.0, k_s, k_d]), rows


def _episode_ok(ep: Any) -> bool:
    return isinstance(ep, dict) and isinstance(ep.get("tracks"), dict) and bool(ep["tracks"])


def obstacle_figure(data: dict[str, Any]):
    """The figure (one panel per episode) of ``episode_tracks`` data; None when it has no episode
    with a track. The caller closes it."""
    episodes = [ep for ep in (data or {}).get("episodes") or [] if _episode_ok(ep)]
    if not episodes:
        return None
    suite = data.get("suite") or {}
    width = float(suite.get("lane_width") or 4.0)
    fp = Footprint(**(data.get("footprint") or {}))
    plt = _plt()
    fig, axes = plt.subplots(len(episodes), 1, figsize=(10, 2.9 * len(episodes)), constrained_layout=True,
                             squeeze=False)
    for ax, ep in zip(axes[:, 0], episodes):
        truths = np.asarray(ep.get("obstacles") or np.zeros((0, 4)), dtype=np.float64).reshape(-1, 4)
        for y, ls in ((0.0, ":"), (width / 2, "-"), (-width / 2, "-")):
            ax.axhline(y, color="0.35", lw=1.0 if ls == "-" else 0.8, ls=ls, zorder=1,
                       label="lane centre" if y == 0 else ("lane edges" if y > 0 else None))
        grown, rows = barrier_rows(truths, fp)
        for i, (row, g, b) in enumerate(zip(truths, grown, rows)):
            ax.add_patch(plt.Rectangle((row[0] - row[2], row[1] - row[3]), 2 * row[2], 2 * row[3], color="0.25",
                                       zorder=3, label="obstacle" if i == 0 else None))
            ax.add_patch(plt.Rectangle((g[0] - g[2], g[1] - g[3]), 2 * g[2], 2 * g[3], fill=False, ls="--",
                                       color="0.45", lw=0.8, zorder=2, label="grown box" if i == 0 else None))
            ax.plot(*boundary(b, power=fp.power), color="black", ls="-.", lw=1.1, zorder=2, label="barrier b = 0" if i == 0 else None)
        for name, tr in ep["tracks"].items():
            s, d = np.asarray(tr.get("s") or [], dtype=float), np.asarray(tr.get("d") or [], dtype=float)
            if s.size == 0 or s.shape != d.shape:
                continue
            style = _look(name)
            jumps = [i for i in tr.get("interventions") or [] if isinstance(i, int) and 0 < i < s.size]
            # an intervention puts the car back in the lane: the path is cut there, not joined
            ax.plot(np.insert(s, jumps, np.nan), np.insert(d, jumps, np.nan), lw=1.6, zorder=4, label=label(name),
                    **style)
            if jumps:
                ax.scatter(s[jumps], d[jumps], marker="D", s=14, color=style["color"], zorder=5,
                           label=f"{label(name)}: intervention (put back)")
            bad = [i for i in tr.get("infeasible") or [] if isinstance(i, int) and 0 <= i < s.size]
            if bad:
                ax.scatter(s[bad], d[bad], s=22, facecolors="none", edgecolors=style["color"], zorder=5,
                           label=f"{label(name)}: barrier infeasible")
            hit = tr.get("collision")
            if isinstance(hit, int) and 0 <= hit < s.size:
                ax.scatter([s[hit]], [d[hit]], marker="X", s=90, color=style["color"], edgecolors="black",
                           zorder=6, label=f"{label(name)}: collision")
        if truths.size:
            ax.set_xlim(max(0.0, truths[:, 0].min() - truths[:, 2].max() - PAD_M),
                        truths[:, 0].max() + truths[:, 2].max() + PAD_M)
        ax.set_ylim(-width / 2 - 0.4, width / 2 + 0.4)
        ax.set_xlabel("arc length s [m]")
        ax.set_ylabel("lateral offset d [m]")
        ax.set_title(f"episode seed {ep.get('seed', '?')}: car centre paths (curvilinear frame, d stretched)",
                     fontsize=9)
        ax.grid(alpha=0.25)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def plot_obstacle_tracks(data: dict[str, Any] | None, path: Path) -> Path | None:
    """Save :func:`obstacle_figure` to ``path`` (PNG); None (nothing written) without episodes."""
    fig = obstacle_figure(data or {})
    if fig is None:
        return None
    atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=DPI))
    _plt().close(fig)
    return path
