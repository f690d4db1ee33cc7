"""Tests for attclf.control.clf_qp: the QP's layout in torch and NumPy."""

import numpy as np
import torch

from attclf.clf import CLFTerms
from attclf.control.clf_qp import clf_qp_arrays, clf_qp_matrices
from attclf.dynamics import VehicleParams


def test_numpy_matrices_equal_torch_matrices():
    g = torch.Generator().manual_seed(0)
    B = 6
    V, LfV = torch.rand(B, generator=g, dtype=torch.float64), torch.randn(B, generator=g, dtype=torch.float64)
    LgV, u_ref = torch.randn(B, 2, generator=g, dtype=torch.float64), torch.randn(B, 2, generator=g, dtype=torch.float64)
    params = VehicleParams(u_a_max=5.0, u_omega_max=0.8)
    ref = clf_qp_matrices(CLFTerms(V, LfV, LgV), u_ref, 1.5, params, (2.0, 3.0), 50.0)
    ours = clf_qp_arrays(V.numpy(), LfV.numpy(), LgV.numpy(), u_ref.numpy(), 1.5, params, (2.0, 3.0), 50.0)
    for a, b in zip(ours, ref):
        assert a.shape == tuple(b.shape)
        np.testing.assert_array_equal(a, b.numpy())


def test_list_matrices_equal_torch_matrices():
    from attclf.control.clf_qp import clf_qp_lists

    params = VehicleParams(u_a_max=5.0, u_omega_max=0.8)
    V, LfV, LgV, u_ref = torch.tensor([0.7]), torch.tensor([-2.0]), torch.tensor([[0.3, -1.2]]), torch.tensor([[1.5, 0.1]])
    ref = clf_qp_matrices(CLFTerms(*(x.double() for x in (V, LfV, LgV))), u_ref.double(), 1.5, params, (2.0, 3.0), 50.0)
    ours = clf_qp_lists(float(V), float(LfV), LgV[0].tolist(), u_ref[0].tolist(), 1.5, params, (2.0, 3.0), 50.0)
    for a, b in zip(ours, ref):
        np.testing.assert_array_equal(np.array(a), b[0].numpy())


def test_controller_step_on_floats_equals_the_batched_control():
    import pytest

    from attclf.control.base import Observation
    from attclf.control.clf_qp import CLFQPController

    ctrl = CLFQPController()
    g = torch.Generator().manual_seed(1)
    lo, hi = torch.tensor([0.0, -1.5, -0.3, 3.0, -0.4]), torch.tensor([50.0, 1.5, 0.3, 14.0, 0.4])
    for _ in range(20):
        x = (lo + (hi - lo) * torch.rand(5, generator=g)).double()
        kappa = float(0.2 * torch.rand(1, generator=g) - 0.1)
        u = ctrl.act(Observation(state=x.numpy(), kappa=kappa))
        slack = ctrl.last_slack
        ref = ctrl.control(x[None], torch.tensor([kappa], dtype=torch.float64))[0]
        np.testing.assert_allclose(u, ref.numpy(), rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(slack, ctrl.last_slack, rtol=1e-9, atol=1e-10)
    with pytest.raises(ValueError, match="singularity"):
        ctrl.act(Observation(state=np.array([0.0, 11.0, 0.0, 8.0, 0.0]), kappa=0.1))
