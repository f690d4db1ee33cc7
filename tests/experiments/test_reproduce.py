"""``attclf reproduce --preset tiny``: every stage end to end, then a resumed run."""

import dataclasses
import json

import pytest

from attclf.commands.reproduce import main
from attclf.errors import UserError
from attclf.experiments.config import KINDS, NORMAL_METHODS, TEACHER_WEIGHT, ReproduceConfig
from attclf.experiments.stages import Stages
from attclf.methods import IMAGE_KINDS, seeded


def test_tiny_reproduction_end_to_end_and_resume(tmp_path, capsys, monkeypatch):
    import torch

    import attclf.data
    from attclf.experiments.plan import train_config
    from attclf.policies.checkpoint import load_checkpoint
    from attclf.training import fit, open_datasets

    opened: list[str] = []  # the splits this process reads (the trainings run on the workers)

    class Recorded(attclf.data.SequenceDataset):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            opened.append(self.split)

    monkeypatch.setattr(attclf.data, "SequenceDataset", Recorded)
    out = tmp_path / "run"
    args = ["--preset", "tiny", "--output", str(out), "--workers", "2", "--drive-steps", "6",
            "--uncertainty-samples", "8"]
    assert main(args) == 0
    # the numbers about the networks come from the test split, never from the one that chose best.pt
    assert "test" in opened and "val" not in opened
    monkeypatch.undo()
    # The policies trained side by side on two workers have the weights of a training here.
    for kind in ("v_e2e", "att_clf_image"):
        cfg = dataclasses.replace(train_config(ReproduceConfig(preset="tiny", output=str(out)), kind),
                                  output=str(tmp_path / kind), resume=False)
        fit(cfg, *open_datasets(cfg))
        a, b = (load_checkpoint(p / "best.pt")["model"] for p in (out / "train" / kind, tmp_path / kind))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), kind
    results = json.loads((out / "results.json").read_text())
    assert set(results["controllers"]) == {*NORMAL_METHODS, "att-clf-state+perception"}  # with perception stages
    assert (out / "train" / "e2e_clf_uref" / "best.pt").exists()
    notes_md = (out / "notes.md").read_text()
    assert "| e2e-clf-uref |" in notes_md and "with the true d, mu, kappa in its QP" in notes_md
    assert "test split" in notes_md and "validation" not in notes_md
    assert "| d, no edge line |" in notes_md and "The stage's single-frame RMSE d over these 2 roads, 95 % interval" in notes_md
    assert "att-CLF (image) was trained with the privileged teacher" in notes_md  # the default --teacher true
    assert json.loads((out / "train" / "att_clf_image" / "config.json").read_text())["teacher"] == str(
        out / "train" / "att_clf_state" / "best.pt")
    table = (out / "table1.md").read_text()
    for row in ("E2E-CLF + learned u_ref", "E2E-CLF + oracle state", "att-CLF (image) + oracle state",
                "att-CLF (state) + perception"):
        assert f"| {row} | Image | " in table and f"| {row} | Image | — |" not in table, row
    glare = json.loads((out / "results_sun-glare.json").read_text())
    assert glare["suite"]["scenario"] == "sun-glare"
    for name in ("report.html", "table1.md", "notes.md", "attention_profile.png", "attention_profile_state.png",
                 "uncertainty_density.png", "deviation_curve.png", "drives/att-clf-image.gif", "frames/sun-glare.png"):
        assert (out / name).exists(), name
    html = (out / "report.html").read_text()
    assert "Table 1" in html
    claims_md = (out / "claims.md").read_text()  # one training seed: intervals, no verdict
    assert "1 seed: not a verdict" in claims_md and "| holds |" not in claims_md and "| does not hold |" not in claims_md
    capsys.readouterr()

    # A second run finds every stage done and redoes none of them.
    assert main(args) == 0
    printed = capsys.readouterr().out
    # data, perception frames, training, 2 evaluations, figures, report
    assert printed.count("done earlier, skipped") == 2 + len(KINDS) + 4


def test_a_run_folder_refuses_another_config(tmp_path):
    Stages(tmp_path, ReproduceConfig(preset="tiny"))
    (tmp_path / "stages.json").write_text(json.dumps({"config": {"preset": "demo"}, "done": {}}))
    with pytest.raises(UserError, match="another config .*preset: 'tiny' here, 'demo' in the run folder"):
        Stages(tmp_path, ReproduceConfig(preset="tiny"))
    # the image att-CLF of a run recorded before --teacher existed trained without a teacher
    (tmp_path / "stages.json").write_text(json.dumps({"config": {"preset": "tiny", "steps": 20}, "done": {}}))
    with pytest.raises(UserError, match="teacher: True here, False in the run folder"):
        Stages(tmp_path, ReproduceConfig(preset="tiny"))
    Stages(tmp_path, ReproduceConfig(preset="tiny", teacher=False))
    with pytest.raises(UserError, match="teacher: True here, False in the run folder"):
        Stages(tmp_path, ReproduceConfig(preset="tiny"))
    (tmp_path / "stages.json").write_text("{not json")
    with pytest.raises(UserError, match="corrupted"):
        Stages(tmp_path, ReproduceConfig(preset="tiny"))


def test_notes_flag_blind_and_shortcut_policies():
    from attclf.report.notes import notes

    q = {"d": {"corr": 0.4, "rmse": 0.2, "std": 0.2, "corr_delta": -0.9, "corr_frozen": 0.99},
         "mu": {"corr": 0.3, "rmse": 0.07, "std": 0.1}, "kappa": {"corr": 0.6, "rmse": 0.01, "std": 0.02}}
    seeing = {"d": dict(q["d"], corr=0.9, corr_frozen=0.1), "mu": q["mu"], "kappa": q["kappa"]}
    text = notes({"e2e-clf": q, "att-clf-image": seeing})
    assert "| e2e-clf | 0.40 |" in text and "| -0.90 | 0.99 |" in text
    assert "e2e-clf did not learn to see the lane" in text and "att-clf-image did not" not in text
    assert "e2e-clf: replacing every image by one fixed frame" in text
    assert "att-clf-image: replacing" not in text
    assert "| e2e-clf | 0.40 | 0.200 | 0.30 | 0.070 | 0.60 | 0.0100 |" in text  # RMSE kappa has a column
    probed = notes({"e2e-clf": q}, probes={"v-e2e": {k: {"corr": 0.9, "rmse": 0.1, "std": 0.2} for k in q}})
    assert "privileged teacher" not in text  # not said unless the caller knows
    assert "was trained with the privileged teacher" in notes({"e2e-clf": q}, teacher=True)
    assert "trained without the privileged teacher (`--teacher false`)" in notes({"e2e-clf": q}, teacher=False)
    assert "| v-e2e (linear probe of its features) | 0.90 | 0.100 | 0.90 | 0.100 | 0.90 | 0.1000 | — | — |" in probed


def test_study_preset_plans_every_learned_policy_with_five_seeds(tmp_path):
    from attclf.experiments.plan import make_plan

    cfg = ReproduceConfig(preset="study", output=str(tmp_path / "study"))
    plan = make_plan(cfg)
    assert cfg.n_seeds == 5 and cfg.suite_episodes == 100
    assert sorted({t.seed for t in plan.train.values()}) == [0, 1, 2, 3, 4] and len(plan.train) == 25
    names = [s.name for s in plan.specs["normal"]]
    methods = (*NORMAL_METHODS, "att-clf-state+perception")  # the modular row: the run has perception stages
    assert cfg.normal_methods == methods
    assert names[:len(methods)] == list(methods)  # seed 0 keeps the names attclf evaluate writes
    per_seed = [m for m in methods if m not in ("nmpc", "clf")]
    assert "att-clf-image+up@2" in names and "nmpc@1" not in names and "e2e-clf+oracle@2" in names
    assert len(names) == len(methods) + 4 * len(per_seed)  # the oracle probes drive every seed
    oracle = next(s for s in plan.specs["normal"] if s.name == "e2e-clf+oracle@1")
    assert oracle.checkpoint.endswith("train/e2e_clf@1/best.pt")  # its base's network at that seed
    # the modular row of seed k: that seed's state policy on that seed's perception stage
    modular = {s.name: s for s in plan.specs["normal"] if s.perception is not None}
    assert sorted(modular) == ["att-clf-state+perception", *(f"att-clf-state+perception@{k}" for k in range(1, 5))]
    assert modular["att-clf-state+perception"].perception.endswith("train/perception/perception.pt")
    assert modular["att-clf-state+perception@3"].perception.endswith("train/perception@3/perception.pt")
    assert modular["att-clf-state+perception@3"].checkpoint.endswith("train/att_clf_state@3/best.pt")
    assert all(s.perception is None for s in plan.specs["normal"] + plan.specs["sun-glare"] if s.name not in modular)
    # without perception stages there is no modular row
    bare = make_plan(dataclasses.replace(cfg, perception="none"))
    assert [s.name for s in bare.specs["normal"]][:len(NORMAL_METHODS)] == list(NORMAL_METHODS)
    assert all(s.perception is None for s in bare.specs["normal"]) and len(bare.specs["normal"]) == len(names) - 5
    spec = next(s for s in plan.specs["sun-glare"] if s.name == "att-clf-image+up@1")
    assert spec.checkpoint.endswith("train/att_clf_image@1/best.pt") and spec.uncertainty_samples == 50
    assert plan.suites["sun-glare"].episodes == 100 and plan.data.episodes == make_plan(
        ReproduceConfig(preset="demo")).data.episodes
    # the image att-CLF of seed k is taught by the state policy of seed k; nothing else is
    for (kind, k), t in plan.train.items():
        taught = kind == "att_clf_image"
        assert t.teacher == (str(tmp_path / "study" / "train" / seeded("att_clf_state", k) / "best.pt")
                             if taught else ""), (kind, k)
        assert t.teacher_weight == TEACHER_WEIGHT if taught else True
    # image policies start from their seed's stage and keep it fixed; from scratch nothing is frozen
    assert all(t.freeze_perception == (kind in IMAGE_KINDS) and bool(t.perception) == (kind in IMAGE_KINDS)
               for (kind, _), t in plan.train.items())
    assert not any(t.freeze_perception or t.perception for t in bare.train.values())
    untaught = make_plan(dataclasses.replace(cfg, teacher=False)).train
    assert all(t.teacher == "" for t in untaught.values())
    assert {key: dataclasses.replace(t, teacher="") for key, t in plan.train.items()} == untaught
    assert not (tmp_path / "study").exists()  # planning writes nothing


@pytest.mark.parametrize("perception", ["pretrained", "none"])
def test_state_policies_train_before_the_image_policies_they_teach(tmp_path, monkeypatch, perception):
    import importlib
    from pathlib import Path

    import attclf.data.perception
    import attclf.training.perception

    rep = importlib.import_module("attclf.experiments.reproduce")
    order: list[str] = []
    frames = dataclasses.make_dataclass("Frames", [("total_frames", int), ("frames_per_s", float), ("frames", int)])
    monkeypatch.setattr(attclf.data.perception, "generate_perception", lambda c: frames(0, 0.0, 0))
    scores = {"all": {q: 0.0 for q in ("d", "mu", "kappa")}}
    monkeypatch.setattr(attclf.training.perception, "train_perception", lambda c: order.append(Path(c.output).name)
                        or {"train_s": 0.0, "load_s": 0.0, "steps": 0, "val_expert": scores})
    monkeypatch.setattr(rep, "stage_train", lambda c, kind, k=0, progress=True: order.append(seeded(kind, k)) or {})
    cfg = ReproduceConfig(preset="tiny", output=str(tmp_path), seeds=2, workers=1, perception=perception)
    stages = Stages(tmp_path, cfg)
    rep.stage_perception_all(cfg, stages)
    rep.stage_train_all(cfg, stages)
    trained = [n for n in order if not n.startswith("perception")]
    assert sorted(trained) == sorted(seeded(kind, k) for kind in KINDS for k in range(2))  # each once
    state = [trained.index(seeded("att_clf_state", k)) for k in range(2)]
    assert max(state) < min(i for i, n in enumerate(trained) if not n.startswith("att_clf_state"))
    assert stages.done("perception-data") == (perception == "pretrained")
    assert [n for n in order if n.startswith("perception")] == (["perception", "perception@1"]
                                                                 if perception == "pretrained" else [])


def test_perception_threads_take_the_cores_fewer_stages_leave_idle():
    from attclf.experiments.plan import perception_threads

    assert perception_threads(2, 1) == 2  # the demo: one stage on two workers
    assert perception_threads(2, 5) == 1 and perception_threads(2, 2) == 1  # the study: one each
    assert perception_threads(8, 3) == 2 and perception_threads(1, 1) == 1 and perception_threads(4, 0) == 1


def test_the_study_retries_a_longer_stage_that_misses_the_d_target_and_the_demo_does_not(tmp_path):
    from attclf.experiments.plan import perception_config

    study = perception_config(ReproduceConfig(preset="study", output=str(tmp_path)), 2)
    assert (study.restarts, study.accept_d, study.seed, study.steps) == (3, 0.05, 2, 14_000)
    demo = perception_config(ReproduceConfig(preset="demo", output=str(tmp_path)))
    assert (demo.restarts, demo.steps) == (1, 10_000)  # one network: the demo's 12 minutes
    assert not demo.window_encoder_grad
    assert dataclasses.replace(study, restarts=1, accept_d=0.0, steps=10_000) == dataclasses.replace(
        perception_config(ReproduceConfig(preset="demo", output=str(tmp_path)), 2))  # otherwise the demo's stage


@pytest.mark.parametrize(("seeds", "threads"), [(1, 2), (3, 1)])
def test_each_perception_stage_trains_on_the_threads_its_workers_leave(tmp_path, monkeypatch, seeds, threads):
    import importlib

    import attclf.data.perception
    import attclf.training.perception
    import attclf.workers

    rep = importlib.import_module("attclf.experiments.reproduce")
    given: dict[str, int] = {}
    frames = dataclasses.make_dataclass("Frames", [("total_frames", int), ("frames_per_s", float), ("frames", int)])
    monkeypatch.setattr(attclf.data.perception, "generate_perception", lambda c: frames(0, 0.0, 0))
    scores = {"all": {q: 0.0 for q in ("d", "mu", "kappa")}}
    monkeypatch.setattr(attclf.training.perception, "train_perception", lambda c: given.setdefault(c.output, c.threads)
                        and {"train_s": 0.0, "load_s": 0.0, "steps": 0, "val_expert": scores})
    monkeypatch.setattr(rep, "stage_train", lambda c, kind, k=0, progress=True: {})
    # the pool's tasks, run here in order (the monkeypatches do not reach worker processes)
    monkeypatch.setattr(attclf.workers, "run_tasks", lambda fn, todo, on_result, **_: [on_result(t, fn(t)) for t in todo])
    cfg = ReproduceConfig(preset="tiny", output=str(tmp_path), seeds=seeds, workers=2)
    rep.stage_perception_all(cfg, Stages(tmp_path, cfg))
    assert len(given) == seeds and set(given.values()) == {threads}


def test_backend_and_address_reach_generation_and_evaluation_and_do_not_block_a_resume(tmp_path, monkeypatch):
    import dataclasses
    import importlib

    import attclf.data
    import attclf.evaluation

    rep = importlib.import_module("attclf.experiments.reproduce")
    summary = dataclasses.make_dataclass("Summary", [("frames", int)])
    cfg = ReproduceConfig(preset="tiny", output=str(tmp_path / "run"), backend="ray", address="10.0.0.1:6379")
    seen = {}
    monkeypatch.setattr(attclf.data, "generate", lambda c: seen.setdefault("data", c) and summary(frames=3))
    monkeypatch.setattr(attclf.evaluation, "evaluate", lambda specs, suite, c: seen.setdefault("eval", c) and {})
    monkeypatch.setattr(attclf.evaluation, "format_table", lambda results: "")
    assert rep.stage_data(cfg) == {"frames": 3}
    rep.stage_evaluate(cfg, "normal", ("clf",), tmp_path / "results.json")
    for stage in ("data", "eval"):
        assert (seen[stage].backend, seen[stage].address) == ("ray", "10.0.0.1:6379"), stage
    assert rep.make_plan(ReproduceConfig(preset="tiny")).data.backend == "local"

    Stages(tmp_path, ReproduceConfig(preset="tiny"))
    Stages(tmp_path, cfg)  # another backend and address resume the same run
    with pytest.raises(UserError, match="seed: 3 here, 0 in the run folder"):
        Stages(tmp_path, ReproduceConfig(preset="tiny", seed=3))
    with pytest.raises(ValueError, match="backend must be one of local, ray, got 'dask'"):
        ReproduceConfig(backend="dask")
    with pytest.raises(ValueError, match="--address '10.0.0.1:6379' needs --backend ray"):
        ReproduceConfig(address="10.0.0.1:6379")
    with pytest.raises(ValueError, match="teacher must be true or false, got 'yes'"):
        ReproduceConfig(teacher="yes")


def test_teacher_flag_on_the_command_line():
    import argparse

    from attclf.config import add_dataclass_args, dataclass_from_args

    parser = argparse.ArgumentParser()
    add_dataclass_args(parser, ReproduceConfig)
    assert dataclass_from_args(parser.parse_args([]), ReproduceConfig).teacher is True
    assert dataclass_from_args(parser.parse_args(["--teacher", "false"]), ReproduceConfig).teacher is False

