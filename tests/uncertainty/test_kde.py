"""The kernel density estimate (attclf.uncertainty.kde) against scipy, torch and NumPy paths."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from attclf.uncertainty import (
    UncertaintyConfig,
    control_grid,
    kde_log_density,
    most_likely_control,
    scott_kernel_covariance,
)

from .test_propagation import run

torch.set_num_threads(1)
F64 = torch.float64


# --------------------------------------------------------------------------- KDE vs scipy


@pytest.mark.parametrize("k", [1, 2])
@pytest.mark.parametrize("n", [2, 7, 50, 200])
def test_kde_matches_scipy(k, n):
    if n <= k:
        pytest.skip("n <= k samples have a singular covariance (scipy raises; see the degenerate tests)")
    rng = np.random.default_rng(n + 10 * k)
    data = rng.normal(size=(n, k)) @ (np.array([[1.0, 0.0], [0.6, 0.2]])[:k, :k]) + rng.normal(size=k)
    points = rng.normal(size=(300, k)) * 1.5
    ref = scipy.stats.gaussian_kde(data.T)
    samples, pts = torch.from_numpy(data), torch.from_numpy(points)
    cov = scott_kernel_covariance(samples)
    np.testing.assert_allclose(cov.numpy(), ref.covariance, rtol=1e-13, atol=0)
    np.testing.assert_allclose(kde_log_density(samples, pts).exp().numpy(), ref(points.T), rtol=1e-11, atol=1e-300)
    np.testing.assert_allclose(kde_log_density(samples, pts).numpy(), ref.logpdf(points.T), rtol=1e-11)


@pytest.mark.parametrize("dims", ["joint", "omega"])
@pytest.mark.parametrize("probes", ["samples", "grid"])
def test_density_at_probes_matches_scipy(dims, probes):
    cfg = UncertaintyConfig(num_samples=60, dims=dims, probes=probes)
    r = run(cfg)
    cols = [0, 1] if dims == "joint" else [1]
    ref = scipy.stats.gaussian_kde(r.control_samples[:, cols].numpy().T)
    assert int(r.kde_rank) == len(cols)
    np.testing.assert_allclose(r.kernel_cov.numpy(), ref.covariance, rtol=1e-12)
    np.testing.assert_allclose(r.density.numpy(), ref(r.probes[:, cols].numpy().T), rtol=1e-10, atol=1e-300)
    # The answer is the argmax of the density over the probes (uniform prior).
    assert torch.equal(r.u, r.probes[int(np.argmax(ref(r.probes[:, cols].numpy().T)))])


@pytest.mark.parametrize("dims", ["joint", "omega"])
def test_box_grid_density_matches_scipy(dims):
    g = torch.Generator().manual_seed(2)
    controls = torch.randn(40, 2, generator=g, dtype=F64) * torch.tensor([2.0, 0.3], dtype=F64)
    out = most_likely_control(controls, UncertaintyConfig(dims=dims, probes="grid", grid_extent="box"))
    cols = [0, 1] if dims == "joint" else [1]
    grid = control_grid((29, 101))
    if dims == "joint":
        assert torch.equal(out["probes"], grid)
    else:
        assert torch.equal(out["probes"][:, 1], torch.linspace(-1, 1, 101, dtype=F64))
    ref = scipy.stats.gaussian_kde(controls[:, cols].numpy().T)
    np.testing.assert_allclose(out["density"].numpy(), ref(out["probes"][:, cols].numpy().T), rtol=1e-10, atol=1e-300)


def test_support_grid_resolves_a_narrow_u_a_spread():
    # QP solutions often differ in u_a by ~1e-4 m/s^2: a grid over the whole box misses that
    # kernel entirely, the support grid does not.
    r = run(UncertaintyConfig(num_samples=60, probes="grid"))
    assert float(r.control_samples[:, 0].std()) < 1e-2
    assert float(r.density.max()) > 1.0
    assert r.probes[:, 0].min() >= r.control_samples[:, 0].min() - 1e-2


def test_batched_kde_equals_per_element():
    g = torch.Generator().manual_seed(3)
    controls = torch.randn(4, 30, 2, generator=g, dtype=F64) * torch.tensor([2.0, 0.3], dtype=F64)
    for cfg in (UncertaintyConfig(), UncertaintyConfig(probes="grid", dims="omega")):
        batched = most_likely_control(controls, cfg)
        for b in range(4):
            single = most_likely_control(controls[b], cfg)
            torch.testing.assert_close(batched["index"][b], single["index"], rtol=0, atol=0)
            torch.testing.assert_close(batched["u"][b], single["u"], rtol=0, atol=1e-15)
            torch.testing.assert_close(batched["density"][b], single["density"], rtol=1e-14, atol=0)


# --------------------------------------------------------------------------- NumPy path


def test_numpy_kde_equals_the_torch_kde_and_scipy():
    """most_likely_control runs in NumPy; its densities equal the public torch KDE and scipy,
    batched with regular and degenerate elements mixed."""
    g = torch.Generator().manual_seed(4)
    controls = torch.randn(3, 40, 2, generator=g, dtype=F64) * torch.tensor([0.5, 0.2], dtype=F64)
    controls[1, :, 1] = 1.0  # u_omega at the bound: a line KDE
    for cfg in (UncertaintyConfig(), UncertaintyConfig(probes="grid"), UncertaintyConfig(dims="omega", probes="grid")):
        out = most_likely_control(controls, cfg)
        cols = [0, 1] if cfg.dims == "joint" else [1]
        for b in (0, 2):
            ref = kde_log_density(controls[b][:, cols], out["probes"][b][:, cols])
            torch.testing.assert_close(out["log_posterior"][b], ref, rtol=1e-12, atol=1e-12)
            kde = scipy.stats.gaussian_kde(controls[b][:, cols].numpy().T)
            np.testing.assert_allclose(out["density"][b].numpy(), kde(out["probes"][b][:, cols].numpy().T), rtol=1e-10,
                                       atol=1e-300)
            single = most_likely_control(controls[b], cfg)
            assert int(single["index"]) == int(out["index"][b])
        assert int(out["kde_rank"][1]) == (1 if cfg.dims == "joint" else 0)


