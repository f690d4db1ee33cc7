"""The evaluation's device option: learned controllers on the CPU (every test) or on CUDA
(those tests skip without a GPU); the flags of ``attclf evaluate`` and ``attclf reproduce``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from attclf.cli import main as attclf_main
from attclf.commands import evaluate as cli
from attclf.control.base import Observation
from attclf.evaluation import (
    EvaluateConfig,
    EvaluationError,
    SuiteConfig,
    evaluate,
    parse_controllers,
    runner,
)
from attclf.experiments.config import ReproduceConfig
from attclf.experiments.stages import Stages
from attclf.policies.checkpoint import load_controller

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
SUITE = SuiteConfig(episodes=1, steps=6)
TIMING = ("inference_ms_median", "inference_ms_p95")
METHODS = ["att-clf-state", "att-clf-image", "att-clf-image+up4", "att-clf-image+oracle"]


def specs(checkpoints):
    return parse_controllers(METHODS, [f"att-clf-state={checkpoints['att_clf_state']}",
                                       f"att-clf-image={checkpoints['att_clf_image']}"])


def run(checkpoints, **kw):
    return evaluate(specs(checkpoints), SUITE, EvaluateConfig(output="", workers=1, progress=False,
                                                              record_episodes=1, **kw))


def no_timing(results):
    return {n: {k: v for k, v in c.items() if k not in TIMING} for n, c in results["controllers"].items()}


def no_work(*args, **kwargs):
    raise AssertionError("an episode ran although the input was bad")


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_cpu_gives_the_same_results_as_the_default_and_keeps_the_resume_keys(checkpoints, no_cuda):
    default, cpu = run(checkpoints), run(checkpoints, device="cpu")
    assert no_timing(default) == no_timing(cpu)
    assert default["suite"]["device"] == cpu["suite"]["device"] == "cpu"
    s = specs(checkpoints)[1]
    assert "device" not in s.describe()  # CPU specs describe themselves as before the option existed
    on_cuda = dataclasses.replace(s, device="cuda")
    assert on_cuda.describe()["device"] == "cuda"
    assert runner.run_key(on_cuda.describe(), SUITE) != runner.run_key(s.describe(), SUITE)


def test_device_flags_validate(tmp_path, monkeypatch, capsys, no_cuda):
    monkeypatch.setattr(runner, "run_episode", no_work)
    out = tmp_path / "r.json"
    assert cli.main(["--controller", "clf", "--device", "cuda", "--output", str(out), "--progress", "false"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--device cuda: torch sees no CUDA GPU" in err and len(err.splitlines()) == 1
    assert not out.exists()
    with pytest.raises(SystemExit) as exc:
        cli.main(["--controller", "clf", "--device", "tpu"])
    assert exc.value.code == 2
    assert "invalid choice: 'tpu'" in capsys.readouterr().err
    with pytest.raises(EvaluationError, match="device must be auto, cpu or cuda, got 'gpu'"):
        EvaluateConfig(device="gpu")
    assert attclf_main(["reproduce", "--preset", "tiny", "--output", str(tmp_path / "run"), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--device cuda: torch sees no CUDA GPU" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match="ReproduceConfig.device must be auto, cpu or cuda, got 'gpu'"):
        ReproduceConfig(device="gpu")


def test_reproduce_passes_the_device_to_training_and_evaluation_and_resumes_across_it(tmp_path, monkeypatch):
    import importlib

    import attclf.evaluation

    rep = importlib.import_module("attclf.experiments.reproduce")
    cfg = ReproduceConfig(preset="tiny", output=str(tmp_path / "run"), device="cpu")
    assert {t.device for t in rep.make_plan(cfg).train.values()} == {"cpu"}
    assert {t.device for t in rep.make_plan(ReproduceConfig(preset="tiny")).train.values()} == {"auto"}
    seen = {}
    monkeypatch.setattr(attclf.evaluation, "evaluate", lambda specs, suite, c: seen.setdefault("eval", c) and {})
    monkeypatch.setattr(attclf.evaluation, "format_table", lambda results: "")
    rep.stage_evaluate(cfg, "normal", ("clf",), tmp_path / "results.json")
    assert seen["eval"].device == "cpu"
    Stages(tmp_path, ReproduceConfig(preset="tiny"))
    Stages(tmp_path, cfg)  # auto and cpu on a CPU machine: the same run


@cuda
def test_cuda_evaluation_matches_the_cpu(checkpoints):
    cpu, gpu = no_timing(run(checkpoints, device="cpu")), run(checkpoints, device="cuda")
    assert gpu["suite"]["device"] == "cuda"
    gpu = no_timing(gpu)
    assert list(gpu) == list(cpu) == METHODS
    for name in METHODS:
        assert gpu[name]["spec"]["device"] == "cuda" and "device" not in cpu[name]["spec"]
        for key in ("mean_deviation_m", "deviation_auc"):
            assert gpu[name][key] == pytest.approx(cpu[name][key], abs=1e-4), (name, key)
        tg, tc = gpu[name]["trajectories"][0], cpu[name]["trajectories"][0]
        for key in ("d", "mu", "u_a", "u_omega", "k1"):
            np.testing.assert_allclose(np.asarray(tg[key], float), np.asarray(tc[key], float), atol=1e-4,
                                       err_msg=f"{name} {key}")


@cuda
def test_learned_policy_on_cuda_returns_cpu_float64_controls(checkpoints):
    cpu = load_controller(checkpoints["att_clf_image"], "att_clf_image")
    gpu = load_controller(checkpoints["att_clf_image"], "att_clf_image", device="cuda")
    assert next(gpu.net.parameters()).device.type == "cuda"
    bc = cpu.net.config.backbone
    rng = np.random.default_rng(0)
    obs = Observation(state=np.array([0.0, 0.1, 0.02, 8.0, 0.01]), kappa=0.0,
                      image=rng.integers(0, 256, (bc.height, bc.width, 3), dtype=np.uint8))
    for _ in range(3):  # the LSTM memory stays on the device between steps
        uc, ug = cpu.act(obs), gpu.act(obs)
        assert ug.dtype == np.float64 and isinstance(ug, np.ndarray)
        np.testing.assert_allclose(ug, uc, atol=1e-4)
