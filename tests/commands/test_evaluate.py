"""attclf.commands.evaluate: the CLI writes results.json, and bad outputs fail before any episode."""

from __future__ import annotations

import pytest

from attclf.commands import evaluate as cli
from attclf.evaluation import read_results, runner


def no_work(*args, **kwargs):
    raise AssertionError("an episode ran although the output is bad")


def test_cli_writes_results_and_removes_the_sidecar(tmp_path, capsys):
    out = tmp_path / "results.json"
    assert cli.main(["--controller", "clf", "--episodes", "1", "--steps", "5", "--workers", "1", "--progress", "false",
                     "--output", str(out)]) == 0
    assert read_results(out)["controllers"]["clf"]["episodes"][0]["steps"] == 5
    assert not (tmp_path / "results.json.partial.jsonl").exists()
    assert "mean|d|" in capsys.readouterr().out


@pytest.mark.parametrize("make, match", [
    (lambda p: p.mkdir() or p, "is a directory"),
    (lambda p: (p.write_text("x"), p / "r.json")[1], "is a file, not a folder"),
])
def test_bad_output_fails_before_any_episode(tmp_path, monkeypatch, capsys, make, match):
    monkeypatch.setattr(runner, "run_episode", no_work)
    out = make(tmp_path / "out")
    assert cli.main(["--controller", "clf", "--episodes", "1", "--steps", "3", "--progress", "false",
                     "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_backend_flags_are_checked(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(runner, "run_episode", no_work)
    assert cli.main(["--controller", "clf", "--address", "auto", "--output", str(tmp_path / "r.json")]) == 2
    assert "needs --backend ray" in capsys.readouterr().err


def test_a_seed_in_the_training_range_is_an_error_unless_allowed(tmp_path, capsys, monkeypatch):
    from attclf.evaluation import HELDOUT_SEED

    for name in ("run_episode", "run_lockstep"):
        monkeypatch.setattr(runner, name, no_work)
    out = tmp_path / "r.json"
    argv = ["--controller", "clf", "--episodes", "1", "--steps", "3", "--progress", "false", "--output", str(out)]
    assert cli.main(argv + ["--seed", str(HELDOUT_SEED - 1)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "inside the training seed range" in err and "--allow-training-seeds" in err
    assert not out.exists()
    monkeypatch.undo()
    assert cli.main(argv + ["--seed", "5", "--allow-training-seeds"]) == 0
    assert read_results(out)["suite"]["seed"] == 5


def test_the_modular_row_from_a_run_folders_layout(tmp_path, capsys):
    import torch

    from attclf.policies import BackboneConfig, HeadConfig, PolicyConfig, build_policy
    from attclf.policies.checkpoint import save_checkpoint
    from attclf.training.perception import PerceptionConfig, estimator, save_perception

    # the layout attclf reproduce writes: train/att_clf_state/best.pt, train/perception/perception.pt
    state, seen = tmp_path / "train" / "att_clf_state" / "best.pt", tmp_path / "train" / "perception" / "perception.pt"
    state.parent.mkdir(parents=True)
    seen.parent.mkdir(parents=True)
    torch.manual_seed(0)
    save_checkpoint(state, build_policy(PolicyConfig(kind="att_clf_state")))
    small = BackboneConfig(channels=(8, 8, 8, 8, 8), groups=4, lstm_hidden=16)
    cfg = PerceptionConfig(policy=PolicyConfig(backbone=small, heads=HeadConfig(sensors_to_estimates=False)),
                           frames="f", data="d")
    save_perception(seen, estimator(cfg), cfg)
    out = tmp_path / "results_modular.json"
    argv = ["--controller", "att-clf-state+perception", "--checkpoint", f"att-clf-state={state}",
            "--episodes", "1", "--steps", "4", "--workers", "1", "--progress", "false", "--output", str(out)]
    assert cli.main(argv + ["--perception", str(seen)]) == 0
    row = read_results(out)["controllers"]["att-clf-state+perception"]
    assert row["observation"] == "image" and row["spec"]["perception"] == str(seen)
    capsys.readouterr()
    assert cli.main(argv) == 2  # the row without its perception stage: one line, before any episode
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--perception PATH" in err
