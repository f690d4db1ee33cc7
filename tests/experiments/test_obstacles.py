"""The obstacle preset's plan (obstacle data, its own policies and suite; the demo unchanged) and
the choice of the figure's episodes."""

from __future__ import annotations

from attclf.experiments.config import OBSTACLE_KINDS, OBSTACLE_METHODS, ReproduceConfig
from attclf.experiments.obstacles import FIGURE_EPISODES, figure_seeds
from attclf.experiments.plan import make_plan
from attclf.methods import POLICY_KINDS, controller_name


def test_obstacle_preset_plans_its_own_data_policies_and_suite(tmp_path):
    cfg = ReproduceConfig(preset="obstacles", output=str(tmp_path / "obstacles"))
    plan = make_plan(cfg)
    assert plan.data.obstacles and cfg.base_preset == "demo" and cfg.n_seeds == 3
    assert OBSTACLE_KINDS == ("att_clf_cbf_state", "v_e2e", "att_clf_cbf_image")
    assert set(plan.train) == {(kind, k) for kind in OBSTACLE_KINDS for k in range(3)}
    assert set(plan.suites) == {"obstacles"} and plan.suites["obstacles"].obstacles is not None
    names = {s.name for s in plan.specs["obstacles"]}
    assert {"nmpc", "clf", "cbf-clf"} <= names
    for kind in OBSTACLE_KINDS:
        assert {controller_name(kind), f"{controller_name(kind)}@1", f"{controller_name(kind)}@2"} <= names
    assert set(OBSTACLE_METHODS) <= names


def test_the_demo_plan_has_no_obstacles(tmp_path):
    plan = make_plan(ReproduceConfig(preset="demo", output=str(tmp_path / "demo")))
    assert not plan.data.obstacles
    assert set(plan.suites) == {"normal", "sun-glare"}
    assert {kind for kind, _ in plan.train} == set(POLICY_KINDS)


def _results(hits: dict[str, list[int]]) -> dict:
    return {"controllers": {name: {"episodes": [{"seed": s, "collisions": int(s in seeds)} for s in range(10, 16)]}
                            for name, seeds in hits.items()}}


def test_figure_seeds_first_episode_and_first_collision_of_an_avoiding_controller():
    seeds = list(range(10, 16))
    assert figure_seeds(None, seeds) == [10]
    # lane keeping alone colliding is no reason to show an episode
    assert figure_seeds(_results({"clf": [11, 12], "cbf-clf": []}), seeds) == [10]
    assert figure_seeds(_results({"clf": [11], "cbf-clf": [14], "v-e2e@2": [13]}), seeds) == [10, 13]
    assert figure_seeds(_results({"cbf-clf": [10]}), seeds) == [10]
    assert len(figure_seeds(_results({"cbf-clf": [11, 12, 13]}), seeds)) == FIGURE_EPISODES
