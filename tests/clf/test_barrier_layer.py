"""Tests for attclf.clf.barrier_layer: the att-CLF QP with hard barrier rows, against the
classical CBF-CLF-QP, its gradients in the gains, and the infeasible frames."""

from __future__ import annotations

import torch

from attclf.clf import AttCLFQP
from attclf.clf.barrier import hocbf_constraint, inflate, obstacle_barrier_terms
from attclf.clf.barrier_layer import AttCLFCBFQP
from attclf.control.cbf_clf_qp import CBFCLFQPController, CBFConfig
from attclf.control.clf_qp import speed_reference
from attclf.dynamics import VehicleParams

P = VehicleParams()
F64 = torch.float64


def _frames(n: int, K: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    r = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=F64)  # noqa: E731
    x = torch.stack((r(0, 40, n), r(-1.2, 1.2, n), r(-0.15, 0.15, n), r(3, 14, n), r(-0.3, 0.3, n)), dim=-1)
    obstacles = torch.stack((x[:, None, 0] + r(6, 45, n, K), r(-1.8, 1.8, n, K), r(0.3, 2.5, n, K),
                             r(0.3, 1.2, n, K)), dim=-1)
    return x, r(-0.03, 0.03, n), obstacles


def test_fixed_gains_and_attention_are_the_classical_cbf_clf_qp():
    """With the classical attention, speed reference and gains the layer is CBFCLFQPController,
    infeasible frames included; the barrier rows hold wherever they were feasible."""
    n, K = 300, 2
    cbf = CBFConfig(p1=1.5, p2=2.5)
    ctrl = CBFCLFQPController(cbf=cbf)
    x, kappa, obstacles = _frames(n, K, seed=3)
    u_ref, infeasible_ref = ctrl.control(x, kappa, obstacles)
    layer = AttCLFCBFQP(footprint=cbf.footprint)
    c = ctrl.clf
    attention = torch.tensor([c.k1, c.k2, c.c1], dtype=F64).expand(n, 3)
    gains = torch.tensor([cbf.p1, cbf.p2], dtype=F64).expand(n, K, 2)
    u, slack, infeasible = layer.forward_barrier(x, kappa, attention, speed_reference(x[:, 3], c.v_target, c.k_v, P),
                                                 obstacles, gains)
    torch.testing.assert_close(u, u_ref, rtol=1e-9, atol=1e-9)
    assert torch.equal(infeasible, infeasible_ref) and 0 < int(infeasible.sum()) < n // 2
    G, h = hocbf_constraint(obstacle_barrier_terms(x, kappa, inflate(obstacles, cbf.footprint), P,
                                                        shape=cbf.footprint.shape), cbf.p1, cbf.p2)
    rows = h - (G @ u.unsqueeze(-1)).squeeze(-1)
    assert bool((rows[~infeasible] >= -1e-7).all()) and slack.shape == (n,)


def test_far_obstacles_leave_the_att_clf_qp_and_the_gains_get_gradients():
    """An obstacle far behind never binds (the att-CLF QP's control); one just ahead in the
    lane moves the control, and the loss reaches its gains through the active row."""
    x = torch.tensor([[0.0, 0.4, 0.0, 9.0, 0.0]], dtype=F64)
    kappa = torch.zeros(1, dtype=F64)
    attention = torch.tensor([[0.5, 0.1, 0.3]], dtype=F64)
    u_ref = torch.zeros(1, 2, dtype=F64)
    layer = AttCLFCBFQP()
    far = torch.tensor([[[-1000.0, 0.4, 2.0, 1.0]]], dtype=F64)
    gains = torch.tensor([[[1.0, 2.0]]], dtype=F64, requires_grad=True)
    u_far, _, _ = layer.forward_barrier(x, kappa, attention, u_ref, far, gains)
    torch.testing.assert_close(u_far, AttCLFQP()(x, kappa, attention, u_ref)[0])
    near = torch.tensor([[[24.0, 0.9, 2.0, 1.0]]], dtype=F64)  # (the stretched ellipse reaches ~14 m behind it)
    u, _, infeasible = layer.forward_barrier(x, kappa, attention, u_ref, near, gains)
    assert not bool(infeasible[0]) and (u - u_far).abs().max() > 0.1
    u.square().sum().backward()
    assert gains.grad is not None and gains.grad.abs().sum() > 0
