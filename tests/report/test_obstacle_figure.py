"""The top-view figure: the barrier boundary is the level set b = 0, and the figure has the
road, the obstacle boxes, the boundaries, one path per controller and the collision and
infeasibility marks; it is written as a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from attclf.clf.barrier import POWER, Footprint, inflate, obstacle_barrier
from attclf.clf.footprint import barrier_footprint
from attclf.report.figures import _plt
from attclf.report.obstacle_figure import (
    barrier_rows,
    boundary,
    obstacle_figure,
    plot_obstacle_tracks,
)

TRUTH = np.array([[50.0, 1.4, 2.2, 0.9], [120.0, -1.3, 0.25, 0.25]])


def _data(collide: bool = True) -> dict:
    s = np.linspace(0, 150, 151)
    tracks = {"clf": {"s": s[:48].tolist(), "d": [0.0] * 48, "collision": 47 if collide else None, "infeasible": [],
                      "interventions": [10]},
              "cbf-clf": {"s": s.tolist(), "d": (-0.5 * np.exp(-((s - 50) / 10) ** 2)).tolist(), "collision": None,
                          "infeasible": [44, 45, 46]}}
    return {"suite": {"lane_width": 4.0}, "footprint": {"half_length": 2.3, "half_width": 0.9, "margin": 0.3},
            "episodes": [{"seed": 1_000_000, "obstacles": TRUTH.tolist(), "tracks": tracks}]}


def test_boundary_is_the_barriers_zero_level_set():
    rows = inflate(TRUTH, Footprint())
    for row in rows:
        s, d = boundary(row, 64)
        x = torch.zeros(64, 5, dtype=torch.float64)
        x[:, 0], x[:, 1] = torch.from_numpy(s), torch.from_numpy(d)
        b = obstacle_barrier(x, torch.from_numpy(row).reshape(1, 1, 4).expand(64, 1, 4).clone())
        assert torch.allclose(b, torch.zeros_like(b), atol=1e-9)
    # it passes outside the grown box's corner (the superellipse's scale 2^(1/P) is for that)
    row = rows[0]
    corner = (TRUTH[0, 2] + 2.3 + 0.3, TRUTH[0, 3] + 0.9 + 0.3)
    assert (corner[0] / row[2]) ** POWER + (corner[1] / row[3]) ** POWER == pytest.approx(1.0)


def test_boundary_of_the_default_heading_aware_ellipse_at_zero_heading():
    """The default barrier (power 2, stretched, heading-aware): the drawn boundary is b = 0 of
    the barrier itself at mu = 0 and passes through the drawn grown box's corners."""
    fp = barrier_footprint()
    grown, rows = barrier_rows(TRUTH, fp)
    raw = torch.from_numpy(np.array(inflate(TRUTH, fp), dtype=np.float64))
    for g, row, r, t in zip(grown, rows, raw, TRUTH):
        s, d = boundary(row, 64, power=fp.power)
        x = torch.zeros(64, 5, dtype=torch.float64)
        x[:, 0], x[:, 1] = torch.from_numpy(s), torch.from_numpy(d)
        b = obstacle_barrier(x, r.reshape(1, 1, 4).expand(64, 1, 4).clone(), fp.shape)
        assert torch.allclose(b, torch.zeros_like(b), atol=1e-9)
        corner = (g[2], g[3])
        assert (corner[0] / row[2]) ** fp.power + (corner[1] / row[3]) ** fp.power == pytest.approx(1.0)
        assert g[2] > t[2] and g[3] > t[3]  # the grown box contains the obstacle


def test_figure_has_the_expected_artists():
    fig = obstacle_figure(_data())
    try:
        (ax,) = fig.axes
        labels = [line.get_label() for line in ax.get_lines()]
        assert {"CLF", "CBF-CLF-QP", "barrier b = 0", "lane centre", "lane edges"} <= set(labels)
        assert sum(lab.startswith("_") or lab == "barrier b = 0" for lab in labels) >= len(TRUTH)  # one per obstacle
        rects = [p for p in ax.patches if type(p).__name__ == "Rectangle"]
        assert len(rects) == 2 * len(TRUTH)  # each obstacle and its grown box
        marks = {c.get_label(): c for c in ax.collections}
        assert "CLF: collision" in marks and len(marks["CLF: collision"].get_offsets()) == 1
        assert len(marks["CBF-CLF-QP: barrier infeasible"].get_offsets()) == 3
        assert len(marks["CLF: intervention (put back)"].get_offsets()) == 1
        clf = next(line for line in ax.get_lines() if line.get_label() == "CLF")
        assert np.isnan(clf.get_xdata()).sum() == 1  # the path is cut where the car was put back
        assert "CBF-CLF-QP: intervention (put back)" not in marks
        assert ax.get_xlim()[0] <= TRUTH[0, 0] - TRUTH[0, 2] and ax.get_xlim()[1] >= TRUTH[1, 0]
    finally:
        _plt().close(fig)
    fig = obstacle_figure(_data(collide=False))
    try:
        assert not any(c.get_label().endswith("collision") for c in fig.axes[0].collections)
    finally:
        _plt().close(fig)


def test_plot_writes_a_png_and_nothing_without_episodes(tmp_path: Path):
    path = plot_obstacle_tracks(_data(), tmp_path / "tracks.png")
    assert path is not None and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_obstacle_tracks({"episodes": []}, tmp_path / "none.png") is None
    assert plot_obstacle_tracks(None, tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()


def test_every_obstacle_row_has_its_own_colour():
    from attclf.report.obstacle_figure import _look
    from attclf.report.obstacles import OBSTACLE_NAMES

    assert len({_look(n)["color"] for n in OBSTACLE_NAMES}) == len(OBSTACLE_NAMES)
    assert _look("nmpc")["linestyle"] == "--" and _look("att-clf-cbf-image")["linestyle"] == "-"
