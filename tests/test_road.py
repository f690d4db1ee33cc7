import math

import numpy as np
import pytest
import torch

from attclf.road import Road, RoadConfig, choice_cdf, weighted_index, wrap_angle


@pytest.mark.parametrize("seed", range(5))
def test_random_roads_have_the_requested_variety(seed):
    road = Road.random(seed)
    assert road.length == pytest.approx(500.0)
    assert road.width == 4.0
    k = road.grid()["kappa"]
    assert np.all(np.abs(k) <= 0.1 + 1e-12)
    assert road.kappa_np(0.0) == 0.0  # lead-in straight


def test_random_roads_cover_sharp_curves_and_s_bends():
    kmax = [np.abs(Road.random(s).knots_kappa).max() for s in range(30)]
    assert max(kmax) > 0.07
    signs = [np.unique(np.sign(Road.random(s).knots_kappa[np.abs(Road.random(s).knots_kappa) > 0.01])).size
             for s in range(30)]
    assert max(signs) == 2  # curves both ways in one road


def test_same_seed_same_road():
    a, b = Road.random(7), Road.random(7)
    np.testing.assert_array_equal(a.knots_kappa, b.knots_kappa)
    assert not np.array_equal(a.knots_kappa, Road.random(8).knots_kappa)


def test_arc_geometry_is_a_circle():
    kappa = 0.05
    road = Road.arc(kappa, 100.0)
    s = torch.linspace(0, 100, 101, dtype=torch.float64)
    x, y, phi = road.centerline(s)
    # Circle of radius 1/kappa centred at (0, 1/kappa).
    r = torch.hypot(x, y - 1 / kappa)
    torch.testing.assert_close(r, torch.full_like(r, 1 / kappa), atol=1e-9, rtol=0)
    torch.testing.assert_close(phi, kappa * s)


def test_clothoid_heading_integrates_curvature():
    road = Road(np.array([0.0, 50.0]), np.array([0.0, 0.1]))
    s = torch.tensor([0.0, 25.0, 50.0], dtype=torch.float64)
    _, _, phi = road.centerline(s)
    torch.testing.assert_close(phi, 0.1 / 50 * s**2 / 2, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", range(3))
def test_world_curvilinear_round_trip(seed):
    road = Road.random(seed)
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(200, generator=g, dtype=torch.float64) * road.length
    d = (torch.rand(200, generator=g, dtype=torch.float64) - 0.5) * 4
    mu = (torch.rand(200, generator=g, dtype=torch.float64) - 0.5) * 2
    X, Y, psi = road.to_world(s, d, mu)
    s2, d2, mu2 = road.to_curvilinear(X.numpy(), Y.numpy(), psi.numpy(), s_hint=s.numpy())
    np.testing.assert_allclose(s2, s.numpy(), atol=1e-8)
    np.testing.assert_allclose(d2, d.numpy(), atol=1e-8)
    np.testing.assert_allclose(wrap_angle(mu2 - mu.numpy()), 0, atol=1e-10)


def test_round_trip_without_hint_on_a_gentle_road():
    road = Road.random(1, RoadConfig(kappa_sharp=(0.03, 0.03), length=200.0))
    s = np.array([10.0, 55.5, 120.0, 190.0])
    X, Y, psi = road.to_world(torch.tensor(s), torch.tensor([0.5, -1.0, 1.9, 0.0]), torch.zeros(4, dtype=torch.float64))
    s2, d2, _ = road.to_curvilinear(X.numpy(), Y.numpy(), psi.numpy())
    np.testing.assert_allclose(s2, s, atol=1e-8)
    np.testing.assert_allclose(d2, [0.5, -1.0, 1.9, 0.0], atol=1e-8)


def test_kappa_is_piecewise_linear_and_continues_past_the_end():
    road = Road(np.array([0.0, 10.0, 20.0]), np.array([0.0, 0.1, 0.1]))
    torch.testing.assert_close(road.kappa(torch.tensor([5.0, 15.0, 30.0, -1.0])), torch.tensor([0.05, 0.1, 0.1, 0.0]))


@pytest.mark.parametrize("knots", [([0.0], [0.0]), ([1.0, 2.0], [0.0, 0.0]), ([0.0, 2.0, 1.0], [0, 0, 0]),
                                   ([0.0, 1.0], [0.0, float("nan")])])
def test_bad_knots_raise(knots):
    with pytest.raises(ValueError):
        Road(np.array(knots[0], dtype=float), np.array(knots[1], dtype=float))


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([3 * math.pi / 2, -3 * math.pi / 2, 0.1])),
                               [-math.pi / 2, math.pi / 2, 0.1])


def test_random_roads_never_come_close_to_themselves():
    # A crossing would put a second road section in the camera's view.
    for seed in range(15):
        assert Road.random(seed).self_clearance() >= RoadConfig().min_clearance


def test_self_clearance_detects_a_loop():
    loop = Road.arc(0.1, 80.0)  # 80 m on a 10 m radius: more than a full circle
    assert loop.self_clearance() < 1.0


@pytest.mark.parametrize("seed", [0, 3])
def test_numpy_world_poses_equal_torch(seed):
    road = Road.random(seed)
    g = np.random.default_rng(seed)
    s = g.uniform(-20, road.length + 20, 200)  # extrapolation past both ends included
    d, mu = g.uniform(-2, 2, 200), g.uniform(-1, 1, 200)
    ref = road.to_world(*(torch.as_tensor(a) for a in (s, d, mu)))
    for ours, theirs in zip(road.to_world_np(s, d, mu), ref):
        np.testing.assert_allclose(ours, theirs.numpy(), rtol=1e-12, atol=1e-9)


def test_multi_road_curvature_numpy_path_equals_torch():
    from attclf.road import MultiRoadCurvature

    roads = [Road.random(k) for k in range(4)]
    s = torch.tensor([-5.0, 10.0, 250.0, 1e4], dtype=torch.float64)
    fast = MultiRoadCurvature(roads)(s)
    ref = torch.stack([r.kappa(s[b]) for b, r in enumerate(roads)])
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-15)
    s.requires_grad_(True)
    MultiRoadCurvature(roads)(s).sum().backward()  # the differentiable path
    assert s.grad is not None and torch.isfinite(s.grad).all()


@pytest.mark.parametrize("seed", range(6))
def test_clears_decides_as_self_clearance_does(seed):
    road = Road._draw(np.random.default_rng(seed), RoadConfig())
    exact = road.self_clearance()
    for threshold in (0.0, 5.0, 15.0, 40.0, 200.0, exact, np.nextafter(exact, 0), np.nextafter(exact, np.inf)):
        assert road.clears(threshold) == (exact >= threshold), threshold


def test_clears_on_a_road_shorter_than_the_separation():
    assert Road.straight(30.0).clears(15.0) and Road.straight(30.0).self_clearance() == math.inf


def test_weighted_index_draws_what_generator_choice_draws():
    p = np.array([0.25, 0.35, 0.2, 0.2])
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    cdf = choice_cdf(p)
    assert [weighted_index(a, cdf) for _ in range(2000)] == [int(b.choice(4, p=p)) for _ in range(2000)]
    assert a.random() == b.random()  # the streams stay in step


@pytest.mark.parametrize("seed, n, s, kappa", [
    (0, 24, [15.330553, 64.165426, 478.195949], [0.04245841, 0.04245841, 0.06736174]),
    (7, 23, [19.504144, 43.463282, 493.250439], [0.08654114, 0.08654114, -0.0520364]),
])
def test_random_roads_are_the_roads_they_always_were(seed, n, s, kappa):
    # Knots 2, 3 and -2 of Road.random(seed) (default RoadConfig) as drawn before the
    # close-pairs self-avoidance test: a change here changes every seed-keyed result.
    r = Road.random(seed)
    assert r.knots_s.size == n
    np.testing.assert_allclose(r.knots_s[[2, 3, -2]], s, atol=1e-6)
    np.testing.assert_allclose(r.knots_kappa[[2, 3, -2]], kappa, atol=1e-8)
