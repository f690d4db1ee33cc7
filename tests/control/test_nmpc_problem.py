"""The NMPC transcription (attclf.control.nmpc_problem): decision-vector layout and bounds."""

from __future__ import annotations

import numpy as np

from attclf.control.nmpc_config import NMPCConfig
from attclf.control.nmpc_problem import NXU, build_problem, join_plan, split_plan, window_size
from attclf.dynamics import CONTROL_DIM, STATE_DIM, VehicleParams


def test_split_undoes_join_in_the_interleaved_layout():
    N = 4
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(N + 1, STATE_DIM)), rng.normal(size=(N, CONTROL_DIM))
    w = join_plan(X, U)
    assert w.shape == (N * NXU + STATE_DIM,)
    assert np.array_equal(w[NXU:NXU + STATE_DIM], X[1])  # x_1 follows (x_0, u_0)
    X2, U2 = split_plan(w, N)
    assert np.array_equal(X2, X) and np.array_equal(U2, U)


def test_the_problem_bounds_the_car_and_its_controls():
    cfg, params = NMPCConfig(N=3), VehicleParams()
    pb = build_problem(cfg, params)
    assert pb.window == window_size(cfg, params) >= 3
    X_lo, U_lo = split_plan(pb.lbx, cfg.N)
    X_hi, U_hi = split_plan(pb.ubx, cfg.N)
    assert np.all(U_lo == [-params.u_a_max, -params.u_omega_max]) and np.all(U_hi == -U_lo)
    assert np.all(X_hi[:, 3] == params.v_max) and np.all(X_lo[:, 4] == -params.delta_max)
    assert pb.lbg.shape == pb.ubg.shape == (cfg.N * pb.ng_stage,)
