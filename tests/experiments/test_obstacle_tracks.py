"""Obstacle episodes driven for the figure and the lane-keeping reference: the same episode as the
evaluation's runner (collision step, |d|), the NMPC with its obstacle slots, no obstacles in the
reference's road."""

from __future__ import annotations

import numpy as np
import pytest

from attclf.evaluation import SuiteConfig, build_controller, run_episode
from attclf.evaluation.episode import make_env
from attclf.experiments.obstacle_tracks import episode_tracks, reference_results, suite_specs

# Held-out episode 1 of the obstacle suite: lane keeping alone hits its second obstacle after
# ~140 steps, the CBF-CLF-QP passes it (docs/obstacles.md's table: CLF collides in most episodes).
SEED = 1_000_001
SUITE = SuiteConfig(episodes=2, steps=150, scenario="obstacles")


def test_specs_give_the_nmpc_its_obstacle_slots():
    specs = {s.name: s for s in suite_specs(["nmpc", "clf"], SUITE)}
    assert specs["nmpc"].obstacle_slots == SUITE.obstacles.count and specs["clf"].obstacle_slots == 0
    plain = {s.name: s for s in suite_specs(["nmpc"], SuiteConfig(episodes=1, scenario="normal"))}
    assert plain["nmpc"].obstacle_slots == 0


def test_tracks_match_the_evaluation_runner():
    data = episode_tracks(suite_specs(["clf", "cbf-clf"], SUITE), SUITE, [SEED])
    (ep,) = data["episodes"]
    assert ep["seed"] == SEED and len(ep["obstacles"]) == SUITE.obstacles.count
    assert data["footprint"]["margin"] > 0 and data["suite"]["scenario"] == "obstacles"
    spec = suite_specs(["clf"], SUITE)[0]
    record = run_episode(build_controller(spec), make_env(SUITE, render=False), SEED)
    clf = ep["tracks"]["clf"]
    assert record["collisions"] == 1
    assert clf["collision"] == len(record["abs_d"])  # the state after the colliding step ends the track
    assert len(clf["s"]) == len(record["abs_d"]) + 1
    np.testing.assert_allclose(np.abs(clf["d"][1:]), record["abs_d"], atol=1e-12)
    assert np.all(np.diff(clf["s"]) > 0)
    cbf = ep["tracks"]["cbf-clf"]
    assert cbf["collision"] is None and all(isinstance(i, int) for i in cbf["infeasible"])
    assert "d_after" not in cbf and "intervened" not in cbf and cbf["interventions"] == []


def test_reference_drives_the_roads_without_obstacles():
    suite = SuiteConfig(episodes=2, steps=120, scenario="obstacles")
    ref = reference_results(suite_specs(["clf"], suite), suite)
    assert ref["suite"]["reference"] is True and ref["suite"]["scenario"] == "obstacles"
    rows = ref["controllers"]["clf"]["episodes"]
    assert [r["seed"] for r in rows] == suite.seeds
    for r in rows:
        assert 0 < r["steps_away"] < suite.steps  # the steps near where the obstacles would stand are not counted
        assert r["mean_abs_d_away"] is not None and r["mean_abs_d_away"] >= 0
    pooled = ref["controllers"]["clf"]["mean_deviation_away_m"]
    assert min(r["mean_abs_d_away"] for r in rows) <= pooled <= max(r["mean_abs_d_away"] for r in rows)


def test_a_suite_without_obstacles_is_refused():
    plain = SuiteConfig(episodes=1, steps=10)
    with pytest.raises(ValueError, match="obstacle suite"):
        episode_tracks(suite_specs(["clf"], plain), plain, [plain.seed])
    with pytest.raises(ValueError, match="obstacle suite"):
        reference_results(suite_specs(["clf"], plain), plain)


def test_last_infeasible_reads_the_controller_or_its_network():
    import torch

    from attclf.experiments.obstacle_tracks import last_infeasible

    class Net:
        last_infeasible = torch.tensor([False, True])

    class Wrapper:
        net = Net()

    class Plain:
        last_infeasible = False

    assert last_infeasible(Wrapper()) and not last_infeasible(Plain()) and not last_infeasible(object())
    Net.last_infeasible = torch.tensor([False])
    assert not last_infeasible(Wrapper())
