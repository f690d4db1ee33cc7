"""Uncertainty propagation (Sec. 4.2, attclf.uncertainty.propagation): the QP at the samples, determinism, gradients, input checks."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from attclf.clf import CLFQPConfig, clf_qp_problem, lane_keeping_clf
from attclf.dynamics import CurvilinearSingularityError
from attclf.qp import solve_qp
from attclf.uncertainty import (
    UncertaintyConfig,
    UncertaintyPropagation,
    most_likely_control,
    propagate,
)

torch.set_num_threads(1)
F64 = torch.float64

# A state estimate like the paper's Fig. 4b: right of centre, heading uncertain around 0.
MEAN = torch.tensor([-0.5, 0.005, 0.01], dtype=F64)
LOG_VAR = torch.log(torch.tensor([0.15, 0.02, 0.004], dtype=F64) ** 2)
ARGS = dict(v=8.0, delta=0.02, k1=0.8, k2=0.5, c1=1.0, u_ref=torch.tensor([0.3, 0.0], dtype=F64))


def run(cfg: UncertaintyConfig, seed: int = 0, **kw):
    args = ARGS | kw
    return propagate(MEAN, LOG_VAR, args["v"], args["delta"], args["k1"], args["k2"], args["c1"], args["u_ref"],
                     cfg, torch.Generator().manual_seed(seed), prior=kw.get("prior"))


def plain_qp(mean: torch.Tensor) -> torch.Tensor:
    x = torch.tensor([[0.0, float(mean[0]), float(mean[1]), ARGS["v"], ARGS["delta"]]], dtype=F64)
    terms = lane_keeping_clf(x, mean[2:3], ARGS["k1"], ARGS["k2"], ARGS["c1"])
    c = CLFQPConfig()  # propagate's defaults: the CLF baseline's constants
    return solve_qp(*clf_qp_problem(terms, ARGS["u_ref"].unsqueeze(0), c.eps, H=(c.H_a, c.H_omega),
                                     slack_weight=c.slack_weight))[0, :2]


# --------------------------------------------------------------------------- propagate


def test_single_sample_equals_plain_qp_at_the_mean():
    for probes in ("samples", "grid"):
        r = run(UncertaintyConfig(num_samples=1, probes=probes))
        torch.testing.assert_close(r.u, plain_qp(MEAN), rtol=0, atol=1e-14)
        torch.testing.assert_close(r.state_samples[0], MEAN, rtol=0, atol=0)


def test_deterministic_under_a_seed():
    cfg = UncertaintyConfig(num_samples=50)
    a, b, c = run(cfg, seed=5), run(cfg, seed=5), run(cfg, seed=6)
    assert torch.equal(a.state_samples, b.state_samples) and torch.equal(a.u, b.u)
    assert not torch.equal(a.state_samples, c.state_samples)
    prop = UncertaintyPropagation(cfg)
    f32 = lambda x: torch.tensor(float(x), dtype=torch.float32).reshape(1, 1)  # noqa: E731  (a control step's heads)
    heads = SimpleNamespace(d_mean=f32(MEAN[0]), mu_mean=f32(MEAN[1]), kappa_mean=f32(MEAN[2]), d_logvar=f32(LOG_VAR[0]),
                            mu_logvar=f32(LOG_VAR[1]), kappa_logvar=f32(LOG_VAR[2]), k1=f32(0.8), k2=f32(0.5),
                            c1=f32(1.0), v=f32(8.0), delta=f32(0.02), u_ref=ARGS["u_ref"].float().reshape(1, 1, 2))
    first = prop.control(heads)
    second = prop.control(heads)  # the generator moved on
    prop.reset()
    assert torch.equal(prop.control(heads), first)
    assert first.shape == (1, 1, 2) and first.dtype == torch.float32 and not torch.equal(first, second)
    assert prop.last.control_samples.shape == (1, 50, 2)
    with pytest.raises(ValueError, match="k1"):
        prop(SimpleNamespace(**(vars(heads) | {"k1": None})))


def test_wrapper_on_the_policy_heads():
    import attclf.policies as policies

    torch.manual_seed(0)
    net = policies.build_policy(policies.PolicyConfig(kind="att_clf_image")).eval()
    bc = net.config.backbone
    image = torch.randint(0, 255, (1, 1, 3, bc.height, bc.width), dtype=torch.uint8)
    inputs = policies.PolicyInputs(sensors=torch.tensor([[[8.0, 0.01]]]), image=image)
    with torch.inference_mode():
        heads, _ = net.heads(inputs)
        plain = net.control(heads)
        prop = UncertaintyPropagation(UncertaintyConfig(num_samples=1), clf=net.config.clf)
        torch.testing.assert_close(prop.control(heads), plain, rtol=1e-5, atol=1e-6)
        u = UncertaintyPropagation(UncertaintyConfig(num_samples=20), clf=net.config.clf).control(heads)
    assert u.shape == plain.shape and torch.isfinite(u).all()


def test_propagate_picks_a_qp_solution_and_is_sensible():
    r = run(UncertaintyConfig(num_samples=100))
    assert r.control_samples.shape == (100, 2) and r.state_samples.shape == (100, 3)
    assert torch.equal(r.u, r.control_samples[int(r.index)])
    # Right of centre (d < 0): the car steers left, as in the paper's Fig. 4b.
    assert float(r.u[1]) > 0
    # Sample statistics follow the predicted Gaussian.
    std = torch.exp(0.5 * LOG_VAR)
    assert torch.all((r.state_samples.mean(0) - MEAN).abs() < 4 * std / 10)


def test_batched_propagate():
    mean = torch.stack((MEAN, MEAN * torch.tensor([-1.0, -1.0, 1.0], dtype=F64)))
    r = propagate(mean, LOG_VAR.expand(2, 3), torch.tensor([8.0, 7.0], dtype=F64), 0.0, 0.8, 0.5, 1.0,
                  torch.zeros(2, 2, dtype=F64), UncertaintyConfig(num_samples=40), torch.Generator().manual_seed(0))
    assert r.u.shape == (2, 2) and r.control_samples.shape == (2, 40, 2) and r.density.shape == (2, 40)
    assert float(r.u[0, 1]) > 0 >= float(r.u[1, 1])


def test_singularity_resample_or_raise():
    near = torch.tensor([0.5, 0.0, 1.5], dtype=F64)  # 1 - d*kappa = 0.25, margin 0.05
    lv = torch.log(torch.tensor([0.2, 0.01, 0.3], dtype=F64) ** 2)
    r = propagate(near, lv, 8.0, 0.0, 0.8, 0.5, 1.0, torch.zeros(2, dtype=F64),
                  UncertaintyConfig(num_samples=200), torch.Generator().manual_seed(0))
    assert r.num_resampled > 0
    assert torch.all(1 - r.state_samples[:, 0] * r.state_samples[:, 2] >= 0.05)
    with pytest.raises(CurvilinearSingularityError):
        propagate(near, lv, 8.0, 0.0, 0.8, 0.5, 1.0, torch.zeros(2, dtype=F64),
                  UncertaintyConfig(num_samples=200, singularity="raise"), torch.Generator().manual_seed(0))
    with pytest.raises(CurvilinearSingularityError, match="mean"):
        propagate(torch.tensor([1.0, 0.0, 1.0], dtype=F64), lv, 8.0, 0.0, 0.8, 0.5, 1.0,
                  torch.zeros(2, dtype=F64), UncertaintyConfig(), torch.Generator())


def test_nan_inputs_raise_clear_errors():
    gen = torch.Generator()
    bad_mean = MEAN.clone()
    bad_mean[1] = math.nan
    with pytest.raises(ValueError, match="mean"):
        propagate(bad_mean, LOG_VAR, 8.0, 0.0, 0.8, 0.5, 1.0, torch.zeros(2, dtype=F64), UncertaintyConfig(), gen)
    with pytest.raises(ValueError, match="log_var"):
        propagate(MEAN, LOG_VAR * math.nan, 8.0, 0.0, 0.8, 0.5, 1.0, torch.zeros(2, dtype=F64), UncertaintyConfig(), gen)
    with pytest.raises(ValueError, match="log_var too large"):
        propagate(MEAN, LOG_VAR + 2000, 8.0, 0.0, 0.8, 0.5, 1.0, torch.zeros(2, dtype=F64), UncertaintyConfig(), gen)
    with pytest.raises(ValueError, match="k1"):
        propagate(MEAN, LOG_VAR, 8.0, 0.0, math.nan, 0.5, 1.0, torch.zeros(2, dtype=F64), UncertaintyConfig(), gen)
    with pytest.raises(ValueError, match="u_ref"):
        propagate(MEAN, LOG_VAR, 8.0, 0.0, 0.8, 0.5, 1.0, torch.tensor([math.nan, 0.0]), UncertaintyConfig(), gen)
    with pytest.raises(ValueError, match="non-finite"):
        most_likely_control(torch.tensor([[0.0, math.nan], [1.0, 0.0]]), UncertaintyConfig())


def test_config_validation():
    for bad in (dict(num_samples=0), dict(dims="both"), dict(probes="random"), dict(grid_size=(1, 5)),
                dict(singularity="clip"), dict(degenerate_tol=0.0)):
        with pytest.raises(ValueError):
            UncertaintyConfig(**bad)


def test_propagated_control_is_differentiable_through_the_chosen_qp():
    """Outside inference, u carries the gradient of the chosen sample's QP solution (the
    reparameterized sample: d u / d mean), and the same values as without gradients."""
    mean = MEAN.clone().requires_grad_(True)
    k1 = torch.tensor(0.8, dtype=F64, requires_grad=True)
    cfg = UncertaintyConfig(num_samples=30)
    r = propagate(mean, LOG_VAR, 8.0, 0.02, k1, 0.5, 1.0, ARGS["u_ref"], cfg, torch.Generator().manual_seed(0))
    with torch.no_grad():
        r0 = propagate(MEAN, LOG_VAR, 8.0, 0.02, 0.8, 0.5, 1.0, ARGS["u_ref"], cfg, torch.Generator().manual_seed(0))
    assert torch.equal(r.u.detach(), r0.u) and int(r.index) == int(r0.index)
    assert r.u.requires_grad and r.control_samples.requires_grad
    r.u[1].backward()
    i = int(r.index)
    # The chosen sample is mean + std * noise: d sample / d mean = I, so d u / d mean is the
    # QP's derivative at that sample.
    s = r0.state_samples[i].clone().requires_grad_(True)
    x = torch.stack((torch.zeros((), dtype=F64), s[0], s[1], torch.tensor(8.0, dtype=F64),
                     torch.tensor(0.02, dtype=F64))).unsqueeze(0)
    c = CLFQPConfig()
    terms = lane_keeping_clf(x, s[2:3], 0.8, 0.5, 1.0, check=False)
    u_i = solve_qp(*clf_qp_problem(terms, ARGS["u_ref"].unsqueeze(0), c.eps, H=(c.H_a, c.H_omega),
                                    slack_weight=c.slack_weight))[0, :2]
    g, = torch.autograd.grad(u_i[1], s)
    torch.testing.assert_close(mean.grad, g, rtol=1e-8, atol=1e-10)
    assert k1.grad is not None


def test_per_batch_eps_builds_the_qp_directly():
    """Tensor-valued QP constants take the direct lane_keeping_clf -> clf_qp_problem path;
    with equal values it agrees with the AttCLFQP layer path."""
    mean = torch.stack((MEAN, MEAN))
    cfg = UncertaintyConfig(num_samples=20)
    a = propagate(mean, LOG_VAR.expand(2, 3), 8.0, 0.02, 0.8, 0.5, 1.0, ARGS["u_ref"], cfg,
                  torch.Generator().manual_seed(1), eps=torch.tensor([2.0, 2.0], dtype=F64))
    b = propagate(mean, LOG_VAR.expand(2, 3), 8.0, 0.02, 0.8, 0.5, 1.0, ARGS["u_ref"], cfg,
                  torch.Generator().manual_seed(1), eps=2.0)
    torch.testing.assert_close(a.control_samples, b.control_samples, rtol=0, atol=1e-12)
    assert torch.equal(a.index, b.index)


def test_float32_inputs_and_numpy_inputs():
    r64 = run(UncertaintyConfig(num_samples=20))
    r32 = propagate(MEAN.float(), LOG_VAR.float(), 8.0, 0.02, 0.8, 0.5, 1.0, ARGS["u_ref"].float(),
                    UncertaintyConfig(num_samples=20), torch.Generator().manual_seed(0))
    assert r32.u.dtype == torch.float32 and r32.control_samples.dtype == torch.float32
    assert torch.equal(r32.u, r32.control_samples[int(r32.index)])  # float32 draws differ from float64 ones
    rnp = propagate(MEAN.numpy(), LOG_VAR.numpy(), 8.0, 0.02, 0.8, 0.5, 1.0, ARGS["u_ref"].numpy(),
                    UncertaintyConfig(num_samples=20), torch.Generator().manual_seed(0))
    assert torch.equal(rnp.u, r64.u)


def test_a_solver_replaces_the_qp_and_its_shape_is_checked():
    # The solver sees the very state samples the default QP would; its controls go to the KDE.
    cfg = UncertaintyConfig(num_samples=6)
    ref = run(cfg)
    seen = []

    def with_solver(solver):
        return propagate(MEAN, LOG_VAR, ARGS["v"], ARGS["delta"], ARGS["k1"], ARGS["k2"], ARGS["c1"], ARGS["u_ref"],
                         cfg, torch.Generator().manual_seed(0), solver=solver)

    shifted = with_solver(lambda states: seen.append(states) or ref.control_samples[None] + 0.01)
    assert torch.equal(seen[0][0], ref.state_samples)
    torch.testing.assert_close(shifted.control_samples, ref.control_samples + 0.01)
    with pytest.raises(ValueError, match=r"solver must return controls \(B, N, 2\)"):
        with_solver(lambda states: states)
