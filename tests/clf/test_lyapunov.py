import math

import pytest
import torch

from attclf.clf import CLFTerms, StateFeedbackCLF, clf_constraint, lane_keeping_clf
from attclf.dynamics import MU, D, VehicleParams, control_affine, derivative

P = VehicleParams()
DT = torch.float64


def random_batch(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.0, -1.5, -0.3, 3.0, -0.4], dtype=DT)
    hi = torch.tensor([100.0, 1.5, 0.3, 14.0, 0.4], dtype=DT)
    x = lo + (hi - lo) * torch.rand(n, 5, generator=g, dtype=DT)
    kappa = (torch.rand(n, generator=g, dtype=DT) - 0.5) * 0.2
    att = 0.2 + 2.8 * torch.rand(n, 3, generator=g, dtype=DT)
    return x, kappa, att


def clf_by_autograd(x, kappa, k1, k2, c1):
    """V written from eq. 12 directly (xi1 = d', xi2 = mu'), Lie derivatives by autograd."""
    x = x.detach().requires_grad_(True)
    xdot0 = derivative(x, torch.zeros(x.shape[:-1] + (2,), dtype=DT), kappa, P)
    V = (x[..., D] + k1 * xdot0[..., D]) ** 2 + c1 * (x[..., MU] + k2 * xdot0[..., MU]) ** 2
    (dV,) = torch.autograd.grad(V.sum(), x)
    f, g = control_affine(x.detach(), kappa, P)
    return V.detach(), (dV * f).sum(-1), (dV.unsqueeze(-1) * g).sum(-2)


def test_lane_keeping_clf_matches_autograd():
    x, kappa, att = random_batch(256)
    terms = lane_keeping_clf(x, kappa, att[:, 0], att[:, 1], att[:, 2], P)
    V, LfV, LgV = clf_by_autograd(x, kappa, att[:, 0], att[:, 1], att[:, 2])
    assert terms.V.shape == (256,) and terms.LfV.shape == (256,) and terms.LgV.shape == (256, 2)
    torch.testing.assert_close(terms.V, V, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(terms.LfV, LfV, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(terms.LgV, LgV, rtol=1e-10, atol=1e-10)


def test_lane_keeping_clf_float32_and_gradients():
    x, kappa, att = random_batch(8, seed=1)
    terms32 = lane_keeping_clf(x.float(), kappa.float(), att[:, 0].float(), att[:, 1].float(), att[:, 2].float())
    assert terms32.LgV.dtype == torch.float32
    att = att.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a: torch.cat([t.reshape(8, -1) for t in lane_keeping_clf(x, kappa, a[:, 0], a[:, 1], a[:, 2])], 1),
        (att,))


def car_clf(kappa):
    f = lambda x: control_affine(x, kappa, P, check=False)[0]  # noqa: E731
    g = lambda x: control_affine(x, kappa, P, check=False)[1]  # noqa: E731
    return StateFeedbackCLF(f, g, outputs=[D, MU], relative_degrees=[2, 2])


def test_general_construction_agrees_with_lane_keeping_clf():
    x, kappa, att = random_batch(64, seed=2)
    k1, k2, c1 = att.unbind(-1)
    general = car_clf(kappa)(x, torch.stack((torch.ones_like(c1), c1), -1), torch.stack((k1, k2), -1))
    closed = lane_keeping_clf(x, kappa, k1, k2, c1, P)
    for a, b in zip(general, closed):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_car_outputs_have_relative_degree_two():
    x, kappa, _ = random_batch(16, seed=3)
    for row in car_clf(kappa).lie_g_of_chain(x):
        assert len(row) == 1 and row[0].abs().max() < 1e-12


def double_integrator():
    f = lambda x: torch.stack((x[..., 1], torch.zeros_like(x[..., 0])), -1)  # noqa: E731
    g = lambda x: torch.stack((torch.zeros_like(x[..., :1]), torch.ones_like(x[..., :1])), -2)  # noqa: E731
    return StateFeedbackCLF(f, g, outputs=[0], relative_degrees=[2])


def triple_integrator():
    f = lambda x: torch.stack((x[..., 1], x[..., 2], torch.zeros_like(x[..., 0])), -1)  # noqa: E731
    g = lambda x: torch.stack((torch.zeros_like(x[..., :1]), torch.zeros_like(x[..., :1]),  # noqa: E731
                               torch.ones_like(x[..., :1])), -2)
    return StateFeedbackCLF(f, g, outputs=[0], relative_degrees=[3])


def min_norm_control(terms: CLFTerms, eps):
    """Smallest u with LfV + LgV u + eps V <= 0 (active with equality when needed)."""
    G, h = clf_constraint(terms, eps)
    viol = torch.clamp(-h, min=0)  # LgV u must be <= h; u = 0 violates by -h when h < 0
    return -(viol / (G * G).sum(-1).clamp_min(1e-300)).unsqueeze(-1) * G


def simulate(terms_fn, f, g, x0, eps, T, dt=2e-2):
    """Continuous-time closed loop (control recomputed at each RK4 stage)."""
    def rhs(x):
        u = min_norm_control(terms_fn(x), eps).detach()
        return (f(x) + (g(x) @ u.unsqueeze(-1)).squeeze(-1)).detach()

    x, Vs = x0, []
    for _ in range(round(T / dt)):
        Vs.append(terms_fn(x).V.detach())
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * dt * k1)
        k3 = rhs(x + 0.5 * dt * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    t = torch.arange(len(Vs), dtype=DT).unsqueeze(-1) * dt
    return x, torch.stack(Vs), t


@pytest.mark.parametrize("system,x0,k", [
    (double_integrator, [[2.0, 0.0], [-1.0, 3.0]], [[0.5]]),
    (triple_integrator, [[1.0, -1.0, 0.5], [0.0, 2.0, 0.0]], [[0.7, 0.1]]),
])
def test_theorem_2_outputs_converge_and_V_decays_at_eps(system, x0, k):
    clf = system()
    x0 = torch.tensor(x0, dtype=DT)
    c = torch.ones(len(x0), 1, dtype=DT)
    k = torch.tensor(k, dtype=DT).expand(len(x0), -1)
    eps = 2.0
    xT, Vs, t = simulate(lambda x: clf(x, c, k), clf.f, clf.g, x0, eps, T=7.0)
    assert torch.all(Vs <= Vs[0] * torch.exp(-eps * t) * (1 + 1e-6) + 1e-12)
    assert xT[:, 0].abs().max() < 1e-3  # the output x_1 itself, not only V, goes to zero


def test_theorem_2_on_the_car_on_a_straight_road():
    kappa = torch.zeros(2, dtype=DT)
    x0 = torch.tensor([[0.0, 1.0, -0.2, 8.0, 0.0], [0.0, -1.5, 0.3, 6.0, 0.1]], dtype=DT)
    f = lambda x: control_affine(x, kappa, P)[0]  # noqa: E731
    g = lambda x: control_affine(x, kappa, P)[1]  # noqa: E731
    xT, Vs, t = simulate(lambda x: lane_keeping_clf(x, kappa, 0.8, 0.5, 1.0, P), f, g, x0, 1.0, T=10.0)
    assert torch.all(Vs <= Vs[0] * torch.exp(-t) * (1 + 1e-6) + 1e-12)
    assert xT[:, D].abs().max() < 1e-3 and xT[:, MU].abs().max() < 1e-3


def test_on_a_curve_V_is_positive_at_steady_cornering():
    # Steady cornering needs mu = -beta (the CoG moves along the road, the body does not),
    # so V = c1 * beta^2 > 0 where d and mu stand still: on a curve the paper's lane-keeping
    # att-CLF has no zero, and the slack of the CLF-QP is what absorbs it.
    kappa, c1 = 0.04, 1.5
    beta = math.asin(kappa * P.l_r)
    delta = math.atan(math.tan(beta) * P.wheelbase / P.l_r)
    x = torch.tensor([[0.0, 0.0, -beta, 8.0, delta]], dtype=DT)
    xdot = derivative(x, torch.zeros(1, 2, dtype=DT), kappa, P)
    assert abs(float(xdot[0, D])) < 1e-12 and abs(float(xdot[0, MU])) < 1e-12
    terms = lane_keeping_clf(x, torch.tensor([kappa], dtype=DT), 0.8, 0.5, c1, P)
    assert float(terms.V[0]) == pytest.approx(c1 * beta**2, rel=1e-9)
    assert abs(float(terms.LfV[0])) < 1e-12  # a steady state: V does not move without control


def test_attention_must_be_positive():
    x, kappa, att = random_batch(4)
    with pytest.raises(ValueError, match="k1"):
        lane_keeping_clf(x, kappa, -att[:, 0], att[:, 1], att[:, 2])
    with pytest.raises(ValueError, match="c"):
        double_integrator()(torch.zeros(1, 2, dtype=DT), torch.zeros(1, 1, dtype=DT), torch.ones(1, 1, dtype=DT))
    with pytest.raises(ValueError, match="shape"):
        double_integrator()(torch.zeros(1, 2, dtype=DT), torch.ones(1, 2, dtype=DT), torch.ones(1, 1, dtype=DT))


def test_lane_keeping_terms_on_numpy_and_floats_match_torch():
    """One closed form, three namespaces: torch (autograd), NumPy (batches), floats (a step)."""
    import numpy as np

    from attclf.clf import lane_keeping_terms
    from attclf.dynamics import DELTA, MATH_OPS, NUMPY_OPS, V

    x, kappa, att = random_batch(50, seed=4)
    ref = lane_keeping_clf(x, kappa, att[:, 0], att[:, 1], att[:, 2], P)
    cols = [x[:, D], x[:, MU], x[:, V], x[:, DELTA], kappa, att[:, 0], att[:, 1], att[:, 2]]
    V_, LfV, Lv, Ld = lane_keeping_terms(*(c.numpy() for c in cols), params=P, ops=NUMPY_OPS)
    for ours, theirs in ((V_, ref.V), (LfV, ref.LfV), (Lv, ref.LgV[:, 0]), (Ld, ref.LgV[:, 1])):
        np.testing.assert_allclose(ours, theirs.numpy(), rtol=1e-13, atol=1e-13)
    for i in range(5):
        terms = lane_keeping_terms(*(float(c[i]) for c in cols), params=P, ops=MATH_OPS)
        assert all(isinstance(t, float) for t in terms)
        np.testing.assert_allclose(terms, [ref.V[i], ref.LfV[i], *ref.LgV[i]], rtol=1e-13, atol=1e-13)
