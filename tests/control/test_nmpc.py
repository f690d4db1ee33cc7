"""NMPC expert: the CasADi model equals the torch model, closed-loop convergence, failure
flagging and fallback, config validation, dt = 1/30 s."""

from __future__ import annotations

import dataclasses
import signal

import numpy as np
import pytest
import torch

from attclf.control.base import Controller, Observation
from attclf.control.casadi_model import derivative_function, rk4_function
from attclf.control.nmpc import NMPCConfig, NMPCController, NMPCStatus
from attclf.dynamics import VehicleParams, derivative, rk4_step
from attclf.evaluation.rollout import rollout
from attclf.road import Road

PARAMS = VehicleParams()


def _random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.column_stack([rng.uniform(0, 50, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 0.5, n),
                         rng.uniform(0, 15, n), rng.uniform(-0.75, 0.75, n)])
    u = np.column_stack([rng.uniform(-7, 7, n), rng.uniform(-1, 1, n)])
    kappa = rng.uniform(-0.1, 0.1, n)
    return x, u, kappa


def test_casadi_derivative_matches_torch():
    rng = np.random.default_rng(0)
    x, u, kappa = _random_states(rng, 200)
    f = derivative_function(PARAMS)
    ours = np.array(f.map(len(x))(x.T, u.T, kappa)).T
    ref = derivative(torch.as_tensor(x), torch.as_tensor(u), torch.as_tensor(kappa), PARAMS).numpy()
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_casadi_rk4_matches_torch_on_the_same_curvature():
    # A road whose knots are the table's samples: then road.kappa is exactly the table's
    # piecewise-linear interpolation and the two RK4 steps must agree to rounding.
    rng = np.random.default_rng(1)
    h, m, dt = 0.5, 12, 0.1
    F = rk4_function(PARAMS, dt, m, h)
    for _ in range(20):
        x, u, _ = _random_states(rng, 1)
        origin = 10.0 + h * rng.integers(0, 20)
        x[0, 0] = origin + rng.uniform(0.0, 2.0)
        table = rng.uniform(-0.1, 0.1, m)
        knots = np.concatenate(([0.0], origin + h * np.arange(m), [origin + h * m + 100.0]))
        road = Road(knots, np.concatenate(([table[0]], table, [table[-1]])))
        ours = np.array(F(x[0], u[0], origin, table)).ravel()
        ref = rk4_step(torch.as_tensor(x[0]), torch.as_tensor(u[0]), dt, road.kappa, PARAMS).numpy()
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_is_a_controller_and_converges_to_the_lane_centre():
    ctrl = NMPCController()
    assert isinstance(ctrl, Controller)
    traj = rollout(ctrl, Road.random(3), np.array([0.0, 1.0, 0.1, 8.0, 0.0]), steps=100, dt=0.1)
    assert len(traj.u) == 100
    assert abs(traj.x[-1, 1]) < 0.05
    assert abs(traj.x[-1, 3] - 8.0) < 0.2
    assert ctrl.counters.failures == 0 and ctrl.counters.steps == 100
    assert ctrl.last_status.success and ctrl.last_status.fallback == "none"
    assert np.all(np.abs(traj.u[:, 0]) <= PARAMS.u_a_max + 1e-6)
    assert np.all(np.abs(traj.u[:, 1]) <= PARAMS.u_omega_max + 1e-6)
    assert np.all(np.abs(traj.x[:, 4]) <= PARAMS.delta_max + 1e-6)


def test_dt_one_thirtieth_works():
    ctrl = NMPCController(NMPCConfig(dt=1 / 30, N=60))
    traj = rollout(ctrl, Road.arc(0.02), np.array([0.0, 0.5, 0.0, 8.0, 0.0]), steps=150, dt=1 / 30)
    assert ctrl.counters.failures == 0
    assert abs(traj.x[-1, 1]) < 0.05


def _obs(x, road):
    return Observation(state=np.asarray(x, dtype=np.float64), kappa=float(road.kappa_np(x[0])), road=road)


def test_failure_is_flagged_and_falls_back_to_the_shifted_plan():
    road = Road.random(5)
    good = NMPCController()
    x = np.array([0.0, 0.8, 0.1, 8.0, 0.0])
    u0 = good.act(_obs(x, road))
    assert good.last_status.success
    _, plan_u = good.last_plan
    np.testing.assert_array_equal(u0, plan_u[0])
    # The same controller state, but one SQP iteration: from a big jump it cannot converge.
    weak = NMPCController(NMPCConfig(max_iter=1))
    weak._plan, weak._u_prev = good._plan, good._u_prev
    jumped = np.array([0.8, -1.2, -0.3, 8.0, 0.0])
    u1 = weak.act(_obs(jumped, road))
    status = weak.last_status
    assert isinstance(status, NMPCStatus)
    assert not status.success and status.fallback == "shifted_plan"
    assert status.iterations >= 1 and status.return_status != "Solve_Succeeded"
    np.testing.assert_array_equal(u1, plan_u[1])
    # Still far off and still one iteration: a second failure follows the same plan one step on.
    u2 = weak.act(_obs(jumped + np.array([0.8, 0, 0, 0, 0]), road))
    assert not weak.last_status.success and weak.last_status.fallback == "shifted_plan"
    np.testing.assert_array_equal(u2, plan_u[2])
    assert weak.counters.failures == 2
    assert weak.counters.failures == weak.counters.shifted_plan + weak.counters.safe_default


def test_failure_without_a_plan_brakes_gently():
    road = Road.straight()
    weak = NMPCController(NMPCConfig(max_iter=1, brake_decel=1.5))
    u = weak.act(_obs(np.array([0.0, 1.5, 0.3, 8.0, 0.0]), road))
    assert not weak.last_status.success
    assert weak.last_status.fallback == "safe_default"
    np.testing.assert_array_equal(u, [-1.5, 0.0])
    assert weak.counters.safe_default == 1 and weak.total_counters.safe_default == 1
    weak.reset()
    assert weak.counters.steps == 0 and weak.total_counters.steps == 1 and weak.last_status is None


def test_infeasible_start_is_a_failure():
    # Steering beyond its bound by more than one step of steering rate can recover: infeasible.
    road = Road.straight()
    ctrl = NMPCController()
    ctrl.act(_obs(np.array([0.0, 0.0, 0.0, 8.0, 0.95]), road))
    assert not ctrl.last_status.success and ctrl.last_status.fallback == "safe_default"


def test_observation_without_road_is_an_error():
    with pytest.raises(ValueError, match="road"):
        NMPCController(NMPCConfig(N=5)).act(Observation(state=np.zeros(5), kappa=0.0))


@pytest.mark.parametrize("field, value, match", [
    ("N", 0, "N must be an integer"), ("N", 2.5, "N must be an integer"), ("dt", 0.0, "dt"),
    ("dt", float("nan"), "dt"), ("w_d", -1.0, "w_d"), ("w_u_a", 0.0, "w_u_a > 0"),
    ("max_iter", 0, "max_iter"), ("kappa_step", -0.5, "kappa_step"), ("solver", "osqp", "solver"),
    ("v_target", float("inf"), "v_target"),
])
def test_config_validation(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(NMPCConfig(), **{field: value})


def test_plans_stay_inside_their_curvature_windows():
    # A tiny margin forces re-solves on moved windows; accepted plans must lie inside them.
    ctrl = NMPCController(NMPCConfig(kappa_margin=0.05, kappa_step=0.5))
    road = Road.random(2)
    x = np.array([0.0, 1.0, 0.2, 6.0, 0.0])
    solves = []
    for _ in range(10):
        ctrl.act(_obs(x, road))
        assert ctrl.last_status.success
        solves.append(ctrl.last_status.solves)
        X, _ = ctrl.last_plan
        assert ctrl._inside_windows(X[:, 0], ctrl._origins)
        x = X[1]
    assert max(solves) >= 2  # the cold start moved off its windows and was solved again


def _solve_with_dm(ctrl: NMPCController) -> np.ndarray:
    """The solver called the plain way (NumPy -> DM) on the workspace's current inputs."""
    inp = ctrl._ws.inputs
    sol = ctrl._problem.solver(**{k: v.copy() for k, v in inp.items()})
    return np.asarray(sol["x"]).ravel()


def test_buffered_solver_call_matches_the_plain_call():
    road = Road.random(4)
    ctrl = NMPCController()
    x = np.array([0.0, 0.9, -0.1, 8.0, 0.0])
    for _ in range(5):
        ctrl.act(_obs(x, road))
        assert ctrl.last_status.success
        w_plain = _solve_with_dm(ctrl)  # the inputs of the solve just done
        np.testing.assert_allclose(ctrl._ws.outputs["x"], w_plain, rtol=0, atol=1e-12)
        x = ctrl.last_plan[0][1]


def test_shallow_copies_after_reset_are_independent_experts():
    # Data generation clones the expert with copy.copy + reset (sharing the built solver);
    # interleaving two clones on different episodes must give each one's solo run.
    import copy

    base = NMPCController()
    a, b = copy.copy(base), copy.copy(base)
    a.reset(), b.reset()
    road_a, road_b = Road.random(1), Road.random(2)
    xa, xb = np.array([0.0, 1.0, 0.1, 8.0, 0.0]), np.array([0.0, -0.7, -0.2, 8.0, 0.0])
    ua, ub = [], []
    for _ in range(15):
        ua.append(a.act(_obs(xa, road_a)))
        ub.append(b.act(_obs(xb, road_b)))
        xa, xb = a.last_plan[0][1], b.last_plan[0][1]
    solo = NMPCController()
    x = np.array([0.0, -0.7, -0.2, 8.0, 0.0])
    for k in range(15):
        np.testing.assert_allclose(solo.act(_obs(x, road_b)), ub[k], rtol=0, atol=1e-12)
        x = solo.last_plan[0][1]


def test_default_tolerance_labels_match_a_tight_solve():
    road = Road.random(6)
    loose, tight = NMPCController(), NMPCController(NMPCConfig(tol=1e-7))
    x = np.array([0.0, 1.2, 0.2, 8.0, 0.0])
    for _ in range(40):
        obs = _obs(x, road)
        u_loose, u_tight = loose.act(obs), tight.act(obs)
        assert loose.last_status.success and tight.last_status.success
        np.testing.assert_allclose(u_loose, u_tight, rtol=0, atol=1e-4)
        x = tight.last_plan[0][1]


def test_steering_rate_weight_smooths_the_labels():
    road, x0 = Road.random(0), np.array([0.0, 1.4, -0.1, 8.0, 0.0])
    jumps = []
    for w in (0.0, 0.3, 3.0):
        traj = rollout(NMPCController(NMPCConfig(w_du_omega=w)), road, x0, steps=60, dt=0.1)
        jumps.append(np.abs(np.diff(traj.u[:, 1])).sum())
    assert jumps[0] > jumps[1] > jumps[2]


@pytest.fixture
def sigint_raises():
    """SIGINT raising KeyboardInterrupt, as in an interactive Python, also where the test process
    inherited it ignored (a shell's background job)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_during_a_solve_is_delivered(sigint_raises):
    # CasADi runs Python's signal handlers inside a solve and clears the KeyboardInterrupt they
    # raise; the controller must hand the interrupt on once the solve returns.
    nmpc = NMPCController()
    road = Road.random(3)
    obs = Observation(state=np.array([0.0, 0.3, 0.05, 8.0, 0.0]), kappa=float(road.kappa_np(np.array([0.0]))[0]), road=road)
    signal.signal(signal.SIGALRM, lambda *_: signal.raise_signal(signal.SIGINT))
    try:
        for trial in range(12):
            nmpc.reset()
            signal.setitimer(signal.ITIMER_REAL, 0.05 + 0.007 * trial)
            with pytest.raises(KeyboardInterrupt):
                for _ in range(2000):
                    nmpc.act(obs)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)


def test_deferred_interrupt_runs_the_previous_handler_after_the_block(sigint_raises):
    from attclf.interrupts import interrupts_deferred

    with pytest.raises(KeyboardInterrupt), interrupts_deferred():
        signal.raise_signal(signal.SIGINT)  # recorded, not raised, inside the block
        reached = True
    assert reached
