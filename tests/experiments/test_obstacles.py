"""The obstacle preset's plan (obstacle data, its own policies and suite; the demo unchanged) and
the choice of the figure's episodes."""

from __future__ import annotations

from attclf.experiments.config import OBSTACLE_METHODS, OBSTACLE_PRESET_KINDS, ReproduceConfig
from attclf.experiments.obstacles import FIGURE_EPISODES, figure_seeds
from attclf.experiments.plan import make_plan
from attclf.methods import POLICY_KINDS, controller_name


def test_obstacle_preset_plans_its_own_data_policies_and_suite(tmp_path):
    cfg = ReproduceConfig(preset="obstacles", output=str(tmp_path / "obstacles"))
    plan = make_plan(cfg)
    assert plan.data.obstacles and cfg.base_preset == "demo" and cfg.n_seeds == 3
    assert OBSTACLE_PRESET_KINDS == ("att_clf_cbf_state", "v_e2e", "att_clf_cbf_image")
    assert set(plan.train) == {(kind, k) for kind in OBSTACLE_PRESET_KINDS for k in range(3)}
    assert set(plan.suites) == {"obstacles"} and plan.suites["obstacles"].obstacles is not None
    names = {s.name for s in plan.specs["obstacles"]}
    assert {"nmpc", "clf", "cbf-clf"} <= names
    for kind in OBSTACLE_PRESET_KINDS:
        assert {controller_name(kind), f"{controller_name(kind)}@1", f"{controller_name(kind)}@2"} <= names
    assert set(OBSTACLE_METHODS) <= names
    # The barrier policy's backbone keeps learning (its obstacle heads need it); its stage is its seed's.
    image = plan.train[("att_clf_cbf_image", 1)]
    assert image.perception and image.perception.endswith("perception@1/perception.pt") and not image.freeze_perception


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


def test_reference_and_tracks_stages_write_what_the_report_reads(tmp_path, monkeypatch):
    import json

    from attclf.experiments import obstacles
    from attclf.report import load_run, write_report

    cfg = ReproduceConfig(preset="obstacles", output=str(tmp_path), episodes=2, steps=60, seeds=1)
    monkeypatch.setattr(obstacles, "OBSTACLE_METHODS", ("clf", "cbf-clf"))  # no checkpoints needed
    rows = [{"seed": 1_000_000 + i, "collisions": 0, "min_clearance": 0.3, "interventions": 0,
             "mean_abs_d_away": 0.05, "obstacles_passed": 1} for i in range(2)]
    (tmp_path / "results_obstacles.json").write_text(json.dumps(
        {"suite": {"scenario": "obstacles", "obstacles": {"count": 2}},
         "controllers": {"clf": {"episodes": rows}, "cbf-clf": {"episodes": rows}}}))
    assert set(obstacles.stage_obstacle_reference(cfg)) == {"clf"}
    assert obstacles.stage_obstacle_tracks(cfg) == {"seeds": [1_000_000], "controllers": 2}
    run = load_run(tmp_path)
    assert run.obstacle_reference is not None and run.obstacle_tracks is not None and run.missing == []
    assert set(run.obstacle_tracks["episodes"][0]["tracks"]) == {"clf", "cbf-clf"}
    write_report(tmp_path)
    assert (tmp_path / "obstacle_tracks.png").is_file()
    assert "CLF without obstacles (reference)" in (tmp_path / "table_obstacles.md").read_text()
