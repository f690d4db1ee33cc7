"""The most likely control over the probes (attclf.uncertainty.probes): known answers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from attclf.uncertainty import (
    UncertaintyConfig,
    control_grid,
    most_likely_control,
)

torch.set_num_threads(1)
F64 = torch.float64


# --------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("dims", ["joint", "omega"])
@pytest.mark.parametrize("probes", ["samples", "grid", "box"])
def test_all_samples_equal_gives_that_control(dims, probes):
    common = torch.tensor([1.25, -0.4], dtype=F64)
    cfg = UncertaintyConfig(dims=dims, probes="grid" if probes == "box" else probes,
                            grid_extent="box" if probes == "box" else "support")
    out = most_likely_control(common.expand(20, 2).clone(), cfg)
    torch.testing.assert_close(out["u"], common, rtol=0, atol=1e-15)
    assert int(out["kde_rank"]) == 0
    assert torch.all(out["kernel_cov"] == 0)


def test_zero_variance_in_one_dim_is_a_line_kde():
    # Every QP saturates u_omega at the bound while u_a still varies.
    g = torch.Generator().manual_seed(1)
    ua = torch.cat((torch.randn(30, generator=g, dtype=F64) * 0.2 + 1.0, torch.randn(10, generator=g, dtype=F64) * 0.2 - 2))
    controls = torch.stack((ua, torch.ones_like(ua)), dim=-1)
    for probes in ("samples", "grid"):
        out = most_likely_control(controls, UncertaintyConfig(probes=probes))
        assert int(out["kde_rank"]) == 1
        assert float(out["u"][1]) == 1.0
        assert abs(float(out["u"][0]) - 1.0) < 0.3
        ref = scipy.stats.gaussian_kde(ua.numpy())
        np.testing.assert_allclose(out["density"].numpy(), ref(out["probes"][:, 0].numpy()), rtol=1e-10)
        assert torch.all(out["probes"][:, 1] == 1.0)


def test_two_samples_lie_on_a_line():
    controls = torch.tensor([[0.5, 0.2], [1.5, 0.6]], dtype=F64)
    out = most_likely_control(controls, UncertaintyConfig(probes="grid"))
    assert int(out["kde_rank"]) == 1
    # Equal modes: the maximum of the line KDE is between them (or at one), on the segment.
    t = (out["u"] - controls[0]) / (controls[1] - controls[0])
    assert abs(float(t[0] - t[1])) < 1e-9 and -0.05 <= float(t[0]) <= 1.05


@pytest.mark.parametrize("dims", ["joint", "omega"])
@pytest.mark.parametrize("probes", ["samples", "grid"])
def test_larger_mode_wins(dims, probes):
    g = torch.Generator().manual_seed(0)
    big = torch.randn(70, 2, generator=g, dtype=F64) * torch.tensor([0.3, 0.05], dtype=F64) + torch.tensor([0.5, 0.5], dtype=F64)
    small = torch.randn(30, 2, generator=g, dtype=F64) * torch.tensor([0.3, 0.05], dtype=F64) + torch.tensor([0.5, -0.5], dtype=F64)
    cfg = UncertaintyConfig(dims=dims, probes=probes, grid_size=(57, 201))
    out = most_likely_control(torch.cat((small, big)), cfg)
    assert abs(float(out["u"][1]) - 0.5) < 0.05


def test_prior_changes_the_answer_when_it_should():
    g = torch.Generator().manual_seed(0)
    big = torch.randn(70, 2, generator=g, dtype=F64) * 0.05 + torch.tensor([0.0, 0.5], dtype=F64)
    small = torch.randn(30, 2, generator=g, dtype=F64) * 0.05 + torch.tensor([0.0, -0.5], dtype=F64)
    controls = torch.cat((big, small))
    cfg = UncertaintyConfig()
    assert float(most_likely_control(controls, cfg)["u"][1]) > 0
    # A prior that mildly prefers left steering does not overturn a 70/30 split...
    mild = lambda u: torch.exp(-0.2 * u[:, 1])  # noqa: E731
    assert float(most_likely_control(controls, cfg, prior=mild)["u"][1]) > 0
    # ...a strong one does; a constant prior changes nothing.
    strong = lambda u: torch.exp(-10.0 * u[:, 1])  # noqa: E731
    assert float(most_likely_control(controls, cfg, prior=strong)["u"][1]) < 0
    const = lambda u: torch.full((u.shape[0],), 3.0, dtype=u.dtype)  # noqa: E731
    assert torch.equal(most_likely_control(controls, cfg, prior=const)["u"], most_likely_control(controls, cfg)["u"])
    with pytest.raises(ValueError, match="zero"):
        most_likely_control(controls, cfg, prior=lambda u: torch.zeros(u.shape[0], dtype=u.dtype))
    with pytest.raises(ValueError, match="negative or NaN"):
        most_likely_control(controls, cfg, prior=lambda u: -torch.ones(u.shape[0], dtype=u.dtype))
    with pytest.raises(ValueError, match=r"\(P, 2\) -> \(P,\)"):
        most_likely_control(controls, cfg, prior=lambda u: torch.ones(3))


def test_grid_covers_the_actuator_box():
    g = control_grid((29, 101))
    assert g.shape == (29 * 101, 2)
    assert float(g[:, 0].min()) == -7 and float(g[:, 0].max()) == 7 and float(g[:, 1].abs().max()) == 1


