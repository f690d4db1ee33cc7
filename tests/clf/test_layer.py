"""Tests for attclf.clf.layer: AttCLFQP against the QP written out by hand, grad-mode
independence, gradients where the CLF row binds, and the input checks."""

import numpy as np
import pytest
import torch

from attclf.clf import AttCLFQP, AttCLFQPConfig, CLFQPConfig, lane_keeping_clf, lane_keeping_terms
from attclf.clf.builder import CLF_ROW, clf_qp_problem
from attclf.dynamics import NUMPY_OPS, VehicleParams
from attclf.qp import solve_qp, solve_qp_full

F64 = torch.float64


def frames(n: int, seed: int = 0, dtype=F64) -> dict:
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)  # noqa: E731
    x = torch.stack((u(0, 100), u(-1.5, 1.5), u(-0.3, 0.3), u(4, 12), u(-0.4, 0.4)), -1)
    out = dict(x=x, kappa=u(-0.1, 0.1), attention=torch.stack((u(0.1, 3), u(0.1, 3), u(0.1, 3)), -1),
               u_ref=torch.stack((u(-7, 7), u(-1, 1)), -1))
    return {k: v.to(dtype) for k, v in out.items()}


def by_hand(x, kappa, attention, u_ref, c: CLFQPConfig, P: VehicleParams):
    """The relaxed CLF-QP of eq. 3 with its five rows written out, one problem at a time."""
    k1, k2, c1 = attention.unbind(-1)
    V, LfV, LgV = lane_keeping_clf(x, kappa, k1, k2, c1, P, check=False)
    z = []
    for i in range(x.shape[0]):
        Q = torch.diag(torch.tensor([c.H_a, c.H_omega, c.slack_weight], dtype=F64))
        p = torch.stack((-c.H_a * u_ref[i, 0], -c.H_omega * u_ref[i, 1], torch.zeros((), dtype=F64)))
        G = torch.tensor([[0.0, 0.0, -1.0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=F64)
        G[0, :2] = LgV[i]
        h = torch.stack((-LfV[i] - c.eps * V[i], *(torch.tensor(b, dtype=F64) for b in
                         (P.u_a_max, P.u_a_max, P.u_omega_max, P.u_omega_max))))
        z.append(solve_qp(Q, p, G, h))
    return torch.stack(z)


@pytest.mark.parametrize("n", [1, 9, 200])
def test_layer_equals_the_qp_written_out_by_hand(n):
    c, P = CLFQPConfig(H_a=3.0, H_omega=0.5, eps=1.5, slack_weight=40.0), VehicleParams(u_a_max=5.0)
    layer = AttCLFQP(AttCLFQPConfig(clf=c, vehicle=P))
    f = frames(n, seed=n)
    u, slack = layer(**f)
    z = by_hand(**f, c=c, P=P)
    assert torch.equal(u, z[:, :2]) and torch.equal(slack, z[:, 2])  # same arithmetic: bit for bit


def test_clf_terms_on_numpy_give_the_same_controls():
    """The CLF terms of the NumPy namespace (the same closed form, other libm) move u by round-off only."""
    c, P = CLFQPConfig(), VehicleParams()
    f = frames(300, seed=4)
    u, _ = AttCLFQP(AttCLFQPConfig(clf=c, vehicle=P))(**f)
    _, d, mu, v, delta = f["x"].numpy().T
    V, LfV, Lv, Ld = lane_keeping_terms(d, mu, v, delta, f["kappa"].numpy(), *f["attention"].numpy().T, P, NUMPY_OPS)
    terms = tuple(torch.from_numpy(a) for a in (V, LfV, np.stack((Lv, Ld), -1)))
    z = solve_qp(*clf_qp_problem(terms, f["u_ref"], c.eps, P, (c.H_a, c.H_omega), c.slack_weight))
    torch.testing.assert_close(u, z[:, :2], rtol=1e-9, atol=1e-8)


def test_forward_is_the_same_with_and_without_grad():
    layer = AttCLFQP()
    f = frames(64, seed=1)
    with torch.no_grad():
        u0, s0 = layer(**f)
    g = {k: v.clone().requires_grad_() for k, v in f.items()}
    u1, s1 = layer(**g)
    assert u1.requires_grad and torch.equal(u0, u1.detach()) and torch.equal(s0, s1.detach())


def test_kernel_and_tensor_paths_give_the_same_controls():
    f = frames(300, seed=5)
    u_k, s_k = AttCLFQP(AttCLFQPConfig(qp_path="kernel"))(**f)
    u_t, s_t = AttCLFQP(AttCLFQPConfig(qp_path="tensor"))(**f)
    # Same active sets; the two paths' float64 arithmetic differs in order (round-off on
    # slacks of up to a few hundred).
    torch.testing.assert_close(u_k, u_t, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(s_k, s_t, rtol=1e-8, atol=1e-9)


def test_leading_shape_and_output_dtype_follow_x():
    f = {k: v.reshape(2, 3, *v.shape[1:]).float() for k, v in frames(6, seed=3).items()}
    u, slack = AttCLFQP()(**f)
    assert u.dtype == torch.float32 and u.shape == (2, 3, 2) and slack.shape == (2, 3)
    u32, _ = AttCLFQP(AttCLFQPConfig(dtype="float32"))(**f)
    torch.testing.assert_close(u32, u, atol=1e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="leading shape"):
        AttCLFQP()(f["x"], f["kappa"][0], f["attention"], f["u_ref"])


def _binding_frames() -> dict:
    """Two frames far off-centre with u_ref = 0: the CLF row binds with a positive multiplier."""
    t = lambda *rows: torch.tensor(rows, dtype=F64)  # noqa: E731
    return dict(x=t([0.0, 0.9, 0.1, 8.0, 0.0], [0.0, -0.4, 0.05, 7.5, 0.05]), kappa=t(0.01, -0.02),
                attention=t([0.8, 0.5, 1.0], [1.1, 0.3, 2.0]), u_ref=t([0.1, 0.0], [0.0, 0.05]))


def test_gradcheck_where_the_clf_row_binds():
    f = _binding_frames()
    c = CLFQPConfig()
    k1, k2, c1 = f["attention"].unbind(-1)
    terms = lane_keeping_clf(f["x"], f["kappa"], k1, k2, c1)
    sol = solve_qp_full(*clf_qp_problem(terms, f["u_ref"], c.eps, H=(c.H_a, c.H_omega), slack_weight=c.slack_weight))
    assert sol.active[:, CLF_ROW].all() and (sol.lam[:, CLF_ROW] > 1e-3).all()
    layer = AttCLFQP()
    args = tuple(v.clone().requires_grad_() for v in f.values())
    torch.autograd.gradcheck(lambda *a: layer(*a)[0], args, eps=1e-6, atol=1e-5)
    u, _ = layer(*args)
    u[:, 1].sum().backward()
    assert (args[2].grad.abs() > 1e-6).all()  # every attention entry moves the steering


def test_H_a_moves_the_clf_correction_from_acceleration_to_steering():
    f = _binding_frames()
    f["u_ref"] = torch.zeros_like(f["u_ref"])
    u = {H_a: AttCLFQP(AttCLFQPConfig(clf=CLFQPConfig(H_a=H_a)))(**f)[0] for H_a in (1.0, 49.0)}
    assert (u[49.0][:, 0].abs() < 0.2 * u[1.0][:, 0].abs()).all()
    assert (u[49.0][:, 1].abs() > u[1.0][:, 1].abs()).all()
    # The cost of the QP is 0.5 (H_a u_a^2 + H_omega u_omega^2 + w slack^2) at u_ref = 0.
    for H_a, (uu, slack) in ((H_a, AttCLFQP(AttCLFQPConfig(clf=CLFQPConfig(H_a=H_a)))(**f)) for H_a in (1.0, 49.0)):
        z = torch.cat((uu, slack[:, None]), -1)
        k1, k2, c1 = f["attention"].unbind(-1)
        c = CLFQPConfig(H_a=H_a)
        P = clf_qp_problem(lane_keeping_clf(f["x"], f["kappa"], k1, k2, c1), f["u_ref"], c.eps, H=(c.H_a, c.H_omega),
                           slack_weight=c.slack_weight)
        assert torch.equal(P[0][:, 0, 0], torch.full((2,), H_a, dtype=F64))
        torch.testing.assert_close(z, solve_qp(*P))


@pytest.mark.parametrize("n", [1, 5])
def test_checks_singularity_attention_and_nan(n):
    layer = AttCLFQP()
    bad = frames(n)
    bad["x"][-1, 1], bad["kappa"][-1] = 10.0, 0.1
    with pytest.raises(ValueError, match="singularity"):
        layer(**bad)
    bad = frames(n)
    bad["attention"][-1, 1] = -1.0
    with pytest.raises(ValueError, match="k2"):
        layer(**bad)
    bad = frames(n)
    bad["u_ref"][-1, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        layer(**bad)


def test_config_is_validated():
    with pytest.raises(ValueError, match="qp_path"):
        AttCLFQPConfig(qp_path="fast")
    with pytest.raises(ValueError, match="dtype"):
        AttCLFQPConfig(dtype="float16")
    with pytest.raises(ValueError, match="H_a"):
        CLFQPConfig(H_a=0.0)


def _one(f: dict, i: int) -> tuple:
    """Frame ``i`` of ``frames`` as solve_one's floats."""
    return f["x"][i].tolist(), float(f["kappa"][i]), f["attention"][i].tolist(), f["u_ref"][i].tolist()


@pytest.mark.parametrize("config", [AttCLFQPConfig(), AttCLFQPConfig(clf=CLFQPConfig(H_a=3.0, eps=1.5, slack_weight=40.0),
                                                                      vehicle=VehicleParams(u_a_max=5.0))])
def test_solve_one_equals_the_forward(config):
    """The float path (CLF terms in math, the kernel called directly) against the batched forward
    on random frames, including binding ones: the same QP, so the same active sets; the CLF
    terms differ by the round-off of the two libms only (an ulp of sin or atan, which the QP's
    solution can amplify a few times: slacks here reach ~20)."""
    layer = AttCLFQP(config)
    f = frames(400, seed=7)
    f["u_ref"] = f["u_ref"].clamp(-config.vehicle.u_a_max, config.vehicle.u_a_max)
    f = {k: torch.cat((v, b)) for (k, v), b in zip(f.items(), _binding_frames().values())}
    u, slack = layer(**f)
    ones = torch.tensor([layer.solve_one(*_one(f, i)) for i in range(u.shape[0])], dtype=F64)
    torch.testing.assert_close(ones[:, :2], u, rtol=1e-11, atol=1e-11)
    torch.testing.assert_close(ones[:, 2], slack, rtol=1e-11, atol=1e-11)
    assert (ones[:, 2] > 1e-3).sum() > 10  # frames where the CLF row needs its slack were among them
    x, kappa, attention, u_ref = _one(f, 0)
    assert layer.solve_one(np.array(x), np.float64(kappa), np.array(attention), np.array(u_ref)) == tuple(ones[0].tolist())


@pytest.mark.parametrize("config", [AttCLFQPConfig(dtype="float32"), AttCLFQPConfig(qp_path="tensor")])
def test_solve_one_of_a_float32_or_tensor_path_layer_is_its_forward(config):
    layer = AttCLFQP(config)
    f = frames(5, seed=8)
    u, slack = layer(**f)
    for i in range(5):
        assert layer.solve_one(*_one(f, i)) == (*u[i].tolist(), float(slack[i]))


def test_solve_one_raises_the_errors_of_the_forward():
    layer = AttCLFQP()
    cases = [("singularity", lambda f: f["x"][0].__setitem__(1, 10.0) or f["kappa"].fill_(0.1)),
             ("k2", lambda f: f["attention"][0].__setitem__(1, -1.0)),
             ("non-finite", lambda f: f["u_ref"][0].__setitem__(0, float("nan"))),
             ("non-finite", lambda f: f["x"][0].__setitem__(0, float("inf")))]  # s is checked too
    for match, spoil in cases:
        f = frames(1, seed=9)
        spoil(f)
        with pytest.raises(ValueError, match=match) as batched:
            layer(**f)
        with pytest.raises(ValueError, match=match) as one:
            layer.solve_one(*_one(f, 0))
        assert str(one.value) == str(batched.value)
    with pytest.raises(ValueError, match="x \\(5,\\)"):
        layer.solve_one([0.0, 0.1, 0.0, 8.0], 0.0, [0.5, 0.1, 0.3], [0.0, 0.0])


def test_solve_one_hands_a_problem_the_kernel_did_not_solve_to_the_forward():
    """Without the checks a NaN reaches the QP: the kernel reports it and the forward's solver
    names it, as for a batch."""
    layer = AttCLFQP(AttCLFQPConfig(check=False))
    f = frames(1, seed=10)
    f["u_ref"][0, 1] = float("nan")
    with pytest.raises(ValueError) as batched:
        layer(**f)
    with pytest.raises(ValueError) as one:
        layer.solve_one(*_one(f, 0))
    assert type(one.value) is type(batched.value) and str(one.value) == str(batched.value)
