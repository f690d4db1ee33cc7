"""Tests for attclf.control.cbf_clf_qp: act's float path against the batched torch path, the
infeasible frames, the errors, and the frames the float path hands to the torch one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.clf.barrier import Footprint, hocbf_constraint, inflate, obstacle_barrier_terms
from attclf.control.base import Observation
from attclf.control.cbf_clf_qp import CBFCLFQPController, CBFConfig
from attclf.dynamics import VehicleParams

P = VehicleParams()
F64 = torch.float64


def _frames(n: int, K: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """States ``(n, 5)``, curvatures ``(n,)`` and obstacle truths ``(n, K, 4)`` a few metres to
    tens of metres ahead, partly in the lane: near ones make the barrier row active or the
    frame infeasible."""
    g = torch.Generator().manual_seed(seed)
    r = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=F64)  # noqa: E731
    x = torch.stack((r(0, 40, n), r(-1.2, 1.2, n), r(-0.15, 0.15, n), r(3, 14, n), r(-0.3, 0.3, n)), dim=-1)
    kappa = r(-0.03, 0.03, n)
    obstacles = torch.stack((x[:, None, 0] + r(6, 45, n, K), r(-1.8, 1.8, n, K), r(0.3, 2.5, n, K),
                             r(0.3, 1.2, n, K)), dim=-1)
    return x, kappa, obstacles


ROAD_ALIGNED = Footprint()  # the boxy superellipse, p = 8, the car's half-size in both half-extents


@pytest.mark.parametrize(("K", "footprint"), [(0, ROAD_ALIGNED), (1, ROAD_ALIGNED), (2, ROAD_ALIGNED),
                                              (2, CBFConfig().footprint)], ids=["0", "1", "2", "2-default"])
def test_act_equals_the_batched_control(K, footprint):
    """act (floats, the compiled kernel) against control (torch terms, solve_qp) frame by frame:
    the same controls and the same infeasible flags, with the barrier rows active and frames
    infeasible among the samples; for the road-aligned box and the default heading-aware one."""
    n = 400
    cbf = CBFConfig(p1=1.5, p2=2.5, footprint=footprint)
    ctrl = CBFCLFQPController(cbf=cbf)
    x, kappa, obstacles = _frames(n, K, seed=K)
    u_ref, infeasible_ref = ctrl.control(x, kappa, obstacles)
    G, h = hocbf_constraint(obstacle_barrier_terms(x, kappa, inflate(obstacles, cbf.footprint), P,
                                                   shape=footprint.shape), cbf.p1, cbf.p2)
    active = 0
    for i in range(n):
        u = ctrl.act(Observation(state=x[i].numpy(), kappa=float(kappa[i]), obstacles=obstacles[i].numpy()))
        assert u.dtype == np.float64 and u.shape == (2,) and ctrl.last_solve_ms > 0
        np.testing.assert_allclose(u, u_ref[i].numpy(), rtol=1e-9, atol=1e-9)
        assert ctrl.last_infeasible == bool(infeasible_ref[i])
        slack = h[i] - G[i] @ torch.from_numpy(u)
        active += int(not ctrl.last_infeasible and bool((slack.abs() < 1e-7).any()))
    assert ctrl.infeasible_frames == int(infeasible_ref.sum())
    if K:
        assert active >= 10 and 5 <= ctrl.infeasible_frames <= n // 2
    else:
        assert active == 0 and ctrl.infeasible_frames == 0


def test_the_infeasible_frame_gets_the_least_violating_control_of_the_torch_path():
    """Close behind a wide obstacle at speed no admissible control keeps the barrier: act flags
    and counts the frame and returns control's relaxed solution, braking as hard as it can."""
    ctrl = CBFCLFQPController()
    x = torch.tensor([[0.0, 0.0, 0.0, 14.0, 0.0]], dtype=F64)
    obstacles = torch.tensor([[[9.0, 0.2, 2.2, 1.5]]], dtype=F64)
    u_ref, infeasible = ctrl.control(x, torch.zeros(1, dtype=F64), obstacles)
    assert bool(infeasible[0])
    for frames in (1, 2):
        u = ctrl.act(Observation(state=x[0].numpy(), kappa=0.0, obstacles=obstacles[0].numpy()))
        assert ctrl.last_infeasible and ctrl.infeasible_frames == frames
        np.testing.assert_allclose(u, u_ref[0].numpy(), rtol=1e-9, atol=1e-9)
        assert u[0] == pytest.approx(-P.u_a_max, abs=1e-6)
    ctrl.act(Observation(state=x[0].numpy(), kappa=0.0, obstacles=None))
    assert not ctrl.last_infeasible and ctrl.infeasible_frames == 2


def test_bad_inputs_raise_the_torch_paths_errors():
    ctrl = CBFCLFQPController()
    state, obstacle = np.array([0.0, 0.3, 0.0, 8.0, 0.0]), np.array([[20.0, 1.0, 2.0, 1.0]])
    with pytest.raises(ValueError, match="singularity"):
        ctrl.act(Observation(state=np.array([0.0, 11.0, 0.0, 8.0, 0.0]), kappa=0.1, obstacles=obstacle))
    with pytest.raises(ValueError, match="half-extents"):
        ctrl.act(Observation(state=state, kappa=0.0, obstacles=obstacle * [1, 1, -3, 1]))
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.act(Observation(state=state, kappa=0.0, obstacles=obstacle * [np.nan, 1, 1, 1]))
    with pytest.raises(ValueError, match=r"\(K, 4\)"):
        ctrl.act(Observation(state=state, kappa=0.0, obstacles=obstacle[:, :3]))
    with pytest.raises(ValueError, match="shape"):
        ctrl.act(Observation(state=state[:4], kappa=0.0, obstacles=obstacle))
    assert ctrl.infeasible_frames == 0


def test_frames_past_the_kernels_row_limit_and_without_the_kernel_run_the_torch_path():
    """More obstacles than the enumeration takes (solve_qp hands those to its interior-point
    path), and a controller without the float path: act still equals control."""
    ctrl = CBFCLFQPController()
    K = ctrl._max_kernel_obstacles + 1
    state = np.array([0.0, 0.3, 0.02, 9.0, 0.0])
    far = np.stack((np.linspace(60, 400, K), np.full(K, 1.5), np.full(K, 1.0), np.full(K, 0.5)), axis=-1)
    near = np.array([[14.0, -0.9, 2.2, 0.9]])
    for obstacles, tol in ((far, 1e-7), (near, 1e-9)):
        u_ref, _ = ctrl.control(torch.from_numpy(state)[None], torch.full((1,), 0.01, dtype=F64),
                                torch.from_numpy(obstacles)[None])
        np.testing.assert_allclose(ctrl.act(Observation(state=state, kappa=0.01, obstacles=obstacles)),
                                   u_ref[0].numpy(), rtol=tol, atol=tol)
    ctrl._float_path = False
    np.testing.assert_array_equal(ctrl.act(Observation(state=state, kappa=0.01, obstacles=near)), u_ref[0].numpy())
