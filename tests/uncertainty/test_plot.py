"""The propagation figure (attclf.uncertainty.plot)."""

from __future__ import annotations

import torch

from attclf.uncertainty import (
    UncertaintyConfig,
    plot_propagation,
)

from .test_propagation import run

torch.set_num_threads(1)


def test_plot(tmp_path):
    r = run(UncertaintyConfig(num_samples=50))
    path = tmp_path / "fig4b.png"
    fig = plot_propagation(r, str(path), title="test")
    assert path.stat().st_size > 1000 and len(fig.axes) == 3


