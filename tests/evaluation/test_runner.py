"""attclf.evaluation.runner: a tiny suite, JSON layout, errors before work, determinism, resume,
learned policies (untrained tiny checkpoints) with and without UP, the process pool."""

from __future__ import annotations

import json

import numpy as np
import pytest

from attclf.commands import evaluate as cli
from attclf.evaluation import (
    ControllerSpec,
    EvaluateConfig,
    EvaluationError,
    SuiteConfig,
    evaluate,
    parse_controllers,
    read_results,
    runner,
    write_results,
)

TINY = SuiteConfig(episodes=2, steps=20)
TIMING = ("inference_ms_median", "inference_ms_p95")


def evaluate_controllers(specs, suite, workers=1, progress=False, record_episodes=0, output=""):
    cfg = EvaluateConfig(output=str(output), workers=workers, progress=progress, record_episodes=record_episodes)
    return evaluate(specs, suite, cfg)


@pytest.fixture(scope="module")
def clf_results():
    return evaluate_controllers(parse_controllers(["clf"]), TINY, workers=1, progress=False, record_episodes=1)


def no_work(*args, **kwargs):
    raise AssertionError("an episode ran although the input was bad")


# ----------------------------------------------------------------------------- a tiny suite

def test_tiny_suite_json_layout(clf_results, tmp_path):
    r = read_results(write_results(tmp_path / "r.json", clf_results))
    assert r == json.loads(json.dumps(clf_results))
    s = r["suite"]
    assert {"name", "episodes", "seed", "steps", "dt", "scenario", "versions"} <= set(s)
    assert (s["episodes"], s["seed"], s["steps"], s["scenario"]) == (2, 1_000_000, 20, "normal")
    assert set(s["versions"]) == {"attclf", "git", "torch", "python"}
    c = r["controllers"]["clf"]
    assert {"observation", "mean_deviation_m", "interventions_per_episode", "off_lane_rate", "inference_ms_median",
            "inference_ms_p95", "deviation_curve", "deviation_auc", "smoothness", "episodes"} <= set(c)
    assert c["observation"] == "state" and 0 <= c["deviation_auc"] <= 1
    assert [e["seed"] for e in c["episodes"]] == [1_000_000, 1_000_001] and all(e["steps"] == 20 for e in c["episodes"])
    assert c["mean_deviation_m"] == pytest.approx(np.mean([e["mean_abs_d"] for e in c["episodes"]]))
    assert set(c["smoothness"]) == {"mean_abs_du_omega", "mean_abs_du_a", "steering_tv"}
    assert 0 < c["inference_ms_median"] <= c["inference_ms_p95"]
    (traj,) = c["trajectories"]
    assert traj["seed"] == 1_000_000 and len(traj["d"]) == len(traj["u_omega"]) == 20 and traj["k1"] is None
    assert abs(traj["d"][0]) <= 1.5 and abs(traj["mu"][0]) <= 0.3


def test_same_suite_twice_gives_the_same_metrics(clf_results):
    again = evaluate_controllers(parse_controllers(["clf"]), TINY, workers=1, progress=False, record_episodes=1)

    def strip(r):
        c = dict(r["controllers"]["clf"])
        for k in TIMING:
            c.pop(k)
        return c

    assert strip(again) == strip(clf_results)


def test_resume_reuses_finished_episodes(tmp_path, monkeypatch):
    out, partial = tmp_path / "r.json", tmp_path / "r.json.partial.jsonl"
    suite = SuiteConfig(episodes=2, steps=5)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "write_results", interrupted)  # every episode done, results.json not yet
    with pytest.raises(KeyboardInterrupt):
        evaluate_controllers(parse_controllers(["clf"]), suite, output=out)
    assert len(partial.read_text().splitlines()) == 2 and not out.exists()
    with partial.open("a") as f:
        f.write('{"key": "cut short by a cra')  # an interrupted write
    monkeypatch.undo()
    monkeypatch.setattr(runner, "run_episode", no_work)
    again = evaluate_controllers(parse_controllers(["clf"]), suite, output=out)
    monkeypatch.undo()
    fresh = evaluate_controllers(parse_controllers(["clf"]), suite)
    strip = lambda r: {k: v for k, v in r["controllers"]["clf"].items() if k not in TIMING}  # noqa: E731
    assert strip(again) == strip(fresh) and read_results(out)["controllers"] == again["controllers"]
    assert not partial.exists()


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("argv, match", [
    (["--controller", "pid"], "unknown controller 'pid'"),
    (["--controller", "att-clf-state"], "needs a checkpoint"),
    (["--controller", "clf", "--episodes", "0"], "episodes must be an int >= 1"),
    (["--controller", "clf", "--controller", "clf"], "more than once"),
    (["--controller", "att-clf-state", "--checkpoint", "/nonexistent/x.pt"], "no checkpoint at"),
    (["--controller", "v-e2e+up", "--checkpoint", "/x.pt"], "uncertainty propagation needs"),
    (["--controller", "clf", "--checkpoint", "/x.pt"], "only allowed with exactly one learned"),
])
def test_bad_input_fails_before_any_work(argv, match, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(runner, "run_episode", no_work)
    out = tmp_path / "r.json"
    assert cli.main(argv + ["--output", str(out), "--progress", "false"]) == 2
    assert match in capsys.readouterr().err
    assert not out.exists()


def test_wrong_kind_checkpoint_fails_before_any_work(checkpoints, monkeypatch):
    monkeypatch.setattr(runner, "run_episode", no_work)
    specs = parse_controllers(["clf", "att-clf-image"], [f"att-clf-image={checkpoints['att_clf_state']}"])
    with pytest.raises(EvaluationError, match="holds a 'att_clf_state' policy, expected 'att_clf_image'"):
        evaluate_controllers(specs, TINY, workers=1, progress=False)
    with pytest.raises(EvaluationError, match="record_episodes"):
        evaluate_controllers(parse_controllers(["clf"]), TINY, workers=1, record_episodes=3)
    with pytest.raises(EvaluationError, match="unknown controller"):
        ControllerSpec(name="x", base="x")


# ----------------------------------------------------------------------------- learned policies

def test_learned_policies_with_and_without_uncertainty(checkpoints):
    specs = parse_controllers(["att-clf-state", "att-clf-image", "att-clf-image+up4"],
                              [f"att-clf-state={checkpoints['att_clf_state']}",
                               f"att-clf-image={checkpoints['att_clf_image']}"])
    assert specs[2].uncertainty_samples == 4 and specs[2].checkpoint == specs[1].checkpoint
    r = evaluate_controllers(specs, SuiteConfig(episodes=1, steps=6), workers=1, progress=False, record_episodes=1)
    c = r["controllers"]
    assert [c[n]["observation"] for n in c] == ["state", "image", "image"]
    for name in c:
        traj = c[name]["trajectories"][0]
        assert len(traj["k1"]) == 6 and all(k > 0 for k in traj["k1"])
        assert np.isfinite(c[name]["mean_deviation_m"])
    assert c["att-clf-image"]["trajectories"][0]["d_hat"] is not None
    assert c["att-clf-state"]["trajectories"][0]["d_hat"] is None


def test_suite_seeds_are_disjoint_from_training_seeds():
    from attclf.evaluation import HELDOUT_SEED
    from attclf.evaluation.episode import episode_options

    assert SuiteConfig().seeds[0] == HELDOUT_SEED and not SuiteConfig().overlaps_training
    assert episode_options(HELDOUT_SEED + 3) == {"road_seed": HELDOUT_SEED + 3, "scene_seed": HELDOUT_SEED + 3}
    from attclf.data.config import EVAL_SEED_START

    assert EVAL_SEED_START == HELDOUT_SEED


def test_process_pool_gives_the_same_metrics_as_one_process():
    suite = SuiteConfig(episodes=4, steps=8)  # two lockstep chunks of two episodes
    one = evaluate_controllers(parse_controllers(["clf"]), suite, workers=1, progress=False)
    two = evaluate_controllers(parse_controllers(["clf"]), suite, workers=2, progress=False)
    for r in (one, two):
        for k in TIMING:
            r["controllers"]["clf"].pop(k)
    assert one["controllers"] == two["controllers"]
