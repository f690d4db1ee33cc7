"""attclf.evaluation.suite: the scenarios; the obstacles scenario through the runner, its records,
its resume rows and the NMPC's obstacle slots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from attclf.evaluation import EvaluateConfig, SuiteConfig, evaluate, parse_controllers, runner
from attclf.evaluation.entries import controller_entries
from attclf.evaluation.sidecar import check_record
from attclf.evaluation.suite import OBSTACLES, SCENARIOS
from attclf.sim.obstacles import ObstacleConfig

# Obstacles close to the start and far into the lane: a lane-centred car reaches one and hits
# it within a few seconds.
NEAR = ObstacleConfig(first_s=(25.0, 30.0), spacing=(20.0, 25.0), intrusion=(1.3, 1.6))


class NearObstacles(SuiteConfig):
    """The obstacles scenario with :data:`NEAR` in place of :data:`OBSTACLES`."""

    @property
    def obstacles(self):
        return NEAR

    def env_config(self, render):
        return dataclasses.replace(super().env_config(render), obstacles=NEAR)


def run(names, suite, **kw):
    return evaluate(parse_controllers(names, dt=suite.dt), suite,
                    EvaluateConfig(**{"output": "", "workers": 1, "progress": False, **kw}))


def test_only_the_obstacles_scenario_puts_obstacles_on_the_road():
    assert "obstacles" in SCENARIOS
    for scenario in SCENARIOS:
        suite = SuiteConfig(episodes=2, scenario=scenario)
        env = suite.env_config(render=False)
        assert env.obstacles is suite.obstacles is (OBSTACLES if scenario == "obstacles" else None)
        assert ("obstacles" in suite.describe()) == (scenario == "obstacles")
    normal = SuiteConfig(episodes=2)
    with_obstacles = SuiteConfig(episodes=2, scenario="obstacles").env_config(False)
    assert dataclasses.replace(with_obstacles, obstacles=None) == normal.env_config(False)


def test_a_short_obstacle_suite_of_clf_and_cbf_clf():
    suite = SuiteConfig(episodes=2, steps=70, scenario="obstacles")
    res = run(["clf", "cbf-clf"], suite)
    for name in ("clf", "cbf-clf"):
        c = res["controllers"][name]
        assert c["observation"] == "state" and {"collisions_per_episode", "min_clearance_m", "mean_min_clearance_m",
                                                  "mean_deviation_away_m", "away_steps"} <= set(c)
        rows = c["episodes"]
        assert all(r["min_clearance"] is not None and r["collisions"] in (0, 1) for r in rows)
        assert 0 <= c["passed_rate"] <= 1
        assert c["min_clearance_m"] == min(r["min_clearance"] for r in rows)
        assert c["collisions_per_episode"] == np.mean([r["collisions"] for r in rows])
        assert all(r["steps"] == 70 or r["collisions"] == 1 for r in rows)
    # The barrier keeps the car further from the obstacles than lane keeping alone does.
    assert res["controllers"]["cbf-clf"]["min_clearance_m"] > res["controllers"]["clf"]["min_clearance_m"]
    assert "collisions/ep" in runner.format_table(res)
    plain = run(["clf"], SuiteConfig(episodes=2, steps=5))["controllers"]["clf"]
    assert "collisions_per_episode" not in plain and "collisions" not in plain["episodes"][0]


def test_collisions_end_episodes_and_their_records_resume(tmp_path, monkeypatch):
    suite = NearObstacles(episodes=3, steps=60, scenario="obstacles")
    out = tmp_path / "r.json"
    first = run(["clf"], suite, output=str(out))["controllers"]["clf"]
    assert first["collisions_per_episode"] > 0 and first["min_clearance_m"] == 0.0
    crashed = [r for r in first["episodes"] if r["collisions"]]
    assert all(r["steps"] < 60 for r in crashed)
    # The crashed episodes' shorter records are well formed rows of this suite, and resume.
    (partial := runner.partial_path_for(out)).write_text("")
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "write_results", interrupted)  # every episode done, results.json not yet
    with pytest.raises(KeyboardInterrupt):
        run(["clf"], suite, output=str(out))
    monkeypatch.undo()
    assert len(partial.read_text().splitlines()) == 3

    def no_work(*args, **kwargs):
        raise AssertionError("a finished episode ran again")

    monkeypatch.setattr(runner, "run_lockstep", no_work)
    monkeypatch.setattr(runner, "run_episode", no_work)
    again = run(["clf"], suite, output=str(out))["controllers"]["clf"]
    assert again["episodes"] == first["episodes"]


def test_check_record_allows_short_episodes_only_after_a_collision():
    suite = SuiteConfig(episodes=1, steps=4, scenario="obstacles")
    rec = {"seed": suite.seed, "abs_d": [0.1, 0.2], "step_ms": [1.0, 1.0], "interventions": 0, "first_exit": None,
           "smoothness": {"mean_abs_du_omega": 0.0}, "scene": {}, "collisions": 1, "min_clearance": 0.0,
           "steps_away": 0, "mean_abs_d_away": None, "obstacles": 2, "obstacles_passed": 0}
    assert check_record(rec, suite, suite.seed) is None
    assert "2 steps, the suite has 4" in check_record({**rec, "collisions": 0}, suite, suite.seed)
    assert "collisions" in check_record({**rec, "collisions": 2}, suite, suite.seed)
    assert "min_clearance" in check_record({**rec, "min_clearance": -1.0}, suite, suite.seed)
    assert "obstacles_passed: 3 of 2" in check_record({**rec, "obstacles_passed": 3}, suite, suite.seed)
    normal = SuiteConfig(episodes=1, steps=4)
    assert "2 steps" in check_record(rec, normal, normal.seed)  # elsewhere a collision is no excuse


def test_the_nmpc_gets_obstacle_slots_on_an_obstacle_suite():
    from attclf.evaluation.controllers import build_controller

    specs = parse_controllers(["nmpc", "clf"], dt=0.1)
    (plain, _), (slots, other) = (controller_entries(specs, SuiteConfig(episodes=1, scenario=s)) for s in
                                  ("normal", "obstacles"))
    assert plain.source.obstacle_slots == 0 and "obstacle_slots" not in plain.spec
    assert slots.source.obstacle_slots == OBSTACLES.count == slots.spec["obstacle_slots"]
    assert plain.key != slots.key and not runner._lockstep_capable(slots) and runner._lockstep_capable(other)
    cfg = build_controller(slots.source).config
    assert cfg.max_obstacles == OBSTACLES.count and 0 < cfg.d_max < 2.0
