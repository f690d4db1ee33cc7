"""Tests for the interior-point path (problems past the enumeration limit), equality rows,
qpth's signature and torch.func."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

from attclf.qp import QPInputError, solve_qp, solve_qp_full, tensor_solve

F64 = torch.float64


def problems(seed: int, B: int, n: int, m: int, q: int = 0):
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(B, n, n, generator=g, dtype=F64)
    Q = L @ L.mT + 0.1 * torch.eye(n, dtype=F64)
    p = 2 * torch.randn(B, n, generator=g, dtype=F64)
    G = torch.randn(B, m, n, generator=g, dtype=F64)
    z0 = torch.randn(B, n, 1, generator=g, dtype=F64)
    h = (G @ z0)[..., 0] + torch.rand(B, m, generator=g, dtype=F64)
    A = torch.randn(B, q, n, generator=g, dtype=F64)
    b = (A @ z0)[..., 0]
    return Q, p, G, h, A, b


def cvxpy_clarabel(Q, p, G, h, A=None, b=None) -> np.ndarray:
    z = cp.Variable(len(p))
    cons = [G @ z <= h] + ([A @ z == b] if A is not None and len(A) else [])
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(Q)) + p @ z), cons).solve(
        solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return z.value


def test_past_the_enumeration_limit_matches_clarabel():
    Q, p, G, h, _, _ = problems(0, 24, 10, 20)  # 616 666 candidate active sets
    sol = solve_qp_full(Q, p, G, h)  # "auto" picks the interior-point path
    assert (sol.residual <= 1e-10).all()
    ref = np.stack([cvxpy_clarabel(*(x[i].numpy() for x in (Q, p, G, h))) for i in range(24)])
    np.testing.assert_allclose(sol.z.numpy(), ref, rtol=0, atol=1e-6)
    explicit = solve_qp(Q, p, G, h, path="ipm")
    assert torch.equal(explicit, sol.z)


@pytest.mark.parametrize("n, m", [(2, 4), (3, 5), (4, 10)])
def test_ipm_equals_the_enumeration(n, m):
    Q, p, G, h, _, _ = problems(n * m, 40, n, m)
    ipm = solve_qp_full(Q, p, G, h, path="ipm")
    enum = solve_qp_full(Q, p, G, h, path="kernel")
    torch.testing.assert_close(ipm.z, enum.z, rtol=0, atol=1e-9)
    torch.testing.assert_close(ipm.lam, enum.lam, rtol=0, atol=1e-8)


def test_ipm_gradcheck_float64():
    Q, p, G, h, A, b = (x[:1].clone().requires_grad_() for x in problems(1, 1, 3, 7, 1))
    assert solve_qp_full(Q, p, G, h, A, b, path="ipm").active.any()  # a row binds: its gradients enter
    assert torch.autograd.gradcheck(lambda *a: solve_qp(*a, path="ipm"), (Q, p, G, h, A, b), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("path", ["kernel", "tensor", "ipm"])
def test_equality_constraints_match_clarabel_and_have_gradients(path):
    Q, p, G, h, A, b = problems(2, 10, 4, 5, 2)
    sol = solve_qp_full(Q, p, G, h, A, b, path=path)
    ref = np.stack([cvxpy_clarabel(*(x[i].numpy() for x in (Q, p, G, h, A, b))) for i in range(10)])
    np.testing.assert_allclose(sol.z.numpy(), ref, rtol=0, atol=1e-6)
    assert ((A @ sol.z[..., None])[..., 0] - b).abs().max() <= 1e-10
    assert sol.nu.shape == (10, 2)
    # stationarity with the equality multipliers
    stat = (Q @ sol.z[..., None])[..., 0] + p + (G.mT @ sol.lam[..., None])[..., 0] + (A.mT @ sol.nu[..., None])[..., 0]
    assert stat.abs().max() <= 1e-9
    args = [x[:1].clone().requires_grad_() for x in (Q, p, G, h, A, b)]
    assert torch.autograd.gradcheck(lambda *a: solve_qp(*a, path=path), args, atol=1e-6, rtol=1e-5)


def test_qpth_signature_with_empty_inequalities():
    Q, p, _, _, A, b = problems(3, 5, 3, 1, 1)
    empty = torch.empty(0, dtype=F64)
    z = solve_qp(Q, p, empty, empty, A, b)
    # min 0.5 z'Qz + p'z  s.t.  a'z = b, in closed form
    K = torch.cat([torch.cat([Q, A.mT], 2), torch.cat([A, torch.zeros(5, 1, 1, dtype=F64)], 2)], 1)
    ref = torch.linalg.solve(K, torch.cat([-p, b], 1))[:, :3]
    torch.testing.assert_close(z, ref, rtol=0, atol=1e-10)
    unconstrained = solve_qp(Q, p, None, None)
    torch.testing.assert_close(unconstrained, torch.linalg.solve(Q, -p), rtol=0, atol=1e-10)
    with pytest.raises(QPInputError, match=r"b: expected shape \(1,\) or \(B, 1\)"):
        solve_qp(Q, p, None, None, A, b[:, :0])


@pytest.mark.parametrize("path", ["kernel", "tensor", "ipm"])
def test_torch_func_grad(path):
    Q, p, G, h, _, _ = (x[0] for x in problems(4, 1, 3, 5))
    w = torch.arange(1.0, 4.0, dtype=F64)
    grad = torch.func.grad(lambda p: (solve_qp(Q, p, G, h, path=path) * w).sum())(p)
    p_ = p.clone().requires_grad_()
    (solve_qp(Q, p_, G, h, path=path) * w).sum().backward()
    assert grad.abs().max() > 0
    torch.testing.assert_close(grad, p_.grad, rtol=1e-9, atol=1e-12)


def test_torch_func_vmap():
    Q, p, G, h, _, _ = problems(5, 6, 3, 5)
    z, ok = torch.func.vmap(lambda p: tensor_solve(Q[0], p, G[0], h[0]))(p)
    assert ok.all()
    torch.testing.assert_close(z, solve_qp(Q[0], p, G[0], h[0]), rtol=0, atol=1e-12)
    with pytest.raises(RuntimeError, match="cannot be traced by torch.func.vmap; use attclf.qp.tensor_solve"):
        torch.func.vmap(lambda p: solve_qp(Q[0], p, G[0], h[0]))(p)
