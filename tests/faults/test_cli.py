"""The ``attclf`` command under user mistakes and Ctrl-C: one line on stderr and exit code 2 for
a user error, ``interrupted; rerun the same command to resume`` and 130 for SIGINT; outputs
and resource limits checked before any work; ``reproduce`` run folders resumed under another
name, with another worker count, and locked against a second run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from attclf import cli
from attclf.errors import UserError
from attclf.experiments.config import ReproduceConfig
from attclf.experiments.stages import Stages
from attclf.runlock import run_lock

SRC = Path(__file__).parents[2] / "src"
UNWRITABLE = Path("/sys/attclf-no-such-folder")  # mkdir fails there, for root too


def _run_cli(args: list[str], capsys) -> tuple[int, str]:
    rc = cli.main(args)
    err = capsys.readouterr().err
    return rc, err


def _one_line_error(rc: int, err: str, command: str, *needles: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"attclf {command}: error: "), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])


# ---------------------------------------------------------------------------- Ctrl-C


def _interrupted_import(sub, argv):
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:  # what Python makes of Ctrl-C while a class body is set up
        raise RuntimeError("Error calling __set_name__ on 'Field' instance") from exc


def test_keyboard_interrupt_inside_an_import(monkeypatch, capsys):
    monkeypatch.setattr(cli, "run_subcommand", _interrupted_import)
    assert cli.main(["drive"]) == 130
    assert capsys.readouterr().err.strip() == "attclf drive: interrupted; rerun the same command to resume"
    monkeypatch.setattr(cli, "run_subcommand", lambda sub, argv: 1 / 0)
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        cli.main(["drive"])


@pytest.mark.parametrize("name", sorted(cli.SUBCOMMANDS))
def test_keyboard_interrupt_in_any_subcommand(name, monkeypatch, capsys):
    def interrupted(sub, argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_subcommand", interrupted)
    assert cli.main([name]) == 130
    assert capsys.readouterr().err.strip() == f"attclf {name}: interrupted; rerun the same command to resume"


def _spawn(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(SRC), "ATTCLF_TRACEBACK": "0"}
    # A shell's background job inherits SIGINT ignored, and Python then keeps ignoring it: the
    # child gets the default disposition back, so Ctrl-C reaches it as it reaches a user's command.
    return subprocess.Popen([sys.executable, "-m", "attclf.cli", *args], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_sigint_mid_work_gives_the_resume_hint(tmp_path):
    """Real SIGINTs, sent once each command has started its work (its output exists)."""
    jobs = {  # name: (argv, file that shows the work has started, seconds to wait after it)
        "demo": (["demo", "--roads", "100000", "--output", "demo"], "demo", 0.3),
        "contact-sheet": (["contact-sheet", "--rows", "20", "--cols", "20", "--out", "sheet/x.png"], "sheet", 0.3),
        "drive": (["drive", "--controller", "clf", "--steps", "3000", "--output", "drv/x.gif"], "drv", 0.3),
        "evaluate": (["evaluate", "--controller", "clf", "--episodes", "1000", "--workers", "1",
                      "--output", "ev/results.json"], "ev/results.json.partial.jsonl", 0.3),
        "reproduce": (["reproduce", "--preset", "tiny", "--workers", "0", "--output", "rep"], "rep", 0.3),
    }
    procs = {name: _spawn(args, tmp_path) for name, (args, _, _) in jobs.items()}
    try:
        started: dict[str, float] = {}
        deadline = time.monotonic() + 90
        while len(started) < len(jobs) and time.monotonic() < deadline:
            for name, (_, marker, wait) in jobs.items():
                if name not in started and any(tmp_path.glob(marker)):
                    started[name] = time.monotonic() + wait
            for name, at in list(started.items()):
                if at is not None and time.monotonic() >= at:
                    procs[name].send_signal(signal.SIGINT)
                    started[name] = None
            time.sleep(0.05)
        while any(at is not None for at in started.values()):
            for name, at in list(started.items()):
                if at is not None and time.monotonic() >= at:
                    procs[name].send_signal(signal.SIGINT)
                    started[name] = None
            time.sleep(0.05)
        for name, p in procs.items():
            _, err = p.communicate(timeout=60)
            assert name in started, (name, "never started its work", err[-2000:])
            assert p.returncode == 130, (name, err[-2000:])
            assert "Traceback" not in err, (name, err[-2000:])
            last = err.rstrip().splitlines()[-1]
            assert last.startswith(f"attclf {name}: interrupted") and last.endswith("rerun the same command to resume")
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


# ---------------------------------------------------------------------------- user errors


def test_bad_flags_and_config_values_are_one_line(capsys):
    _one_line_error(*_run_cli(["demo", "--roads", "0"], capsys), "demo", "roads >= 1")
    _one_line_error(*_run_cli(["reproduce", "--preset", "tiny", "--seeds", "-1"], capsys), "reproduce",
                    "seeds", "-1")
    rc = cli.main(["demo", "--no-such-flag"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--no-such-flag" in err[0]


def test_unwritable_outputs_fail_before_the_work(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _one_line_error(*_run_cli(["demo", "--output", str(a_file)], capsys), "demo", "is a file")
    _one_line_error(*_run_cli(["demo", "--output", str(UNWRITABLE)], capsys), "demo", str(UNWRITABLE))
    _one_line_error(*_run_cli(["contact-sheet", "--out", str(tmp_path)], capsys), "contact-sheet", "is a folder")
    _one_line_error(*_run_cli(["contact-sheet", "--out", str(a_file / "x.png")], capsys), "contact-sheet")
    _one_line_error(*_run_cli(["drive", "--controller", "clf", "--output", str(UNWRITABLE / "x.gif")], capsys),
                    "drive", "cannot")
    _one_line_error(*_run_cli(["reproduce", "--preset", "tiny", "--output", str(a_file)], capsys), "reproduce",
                    "is a file")
    assert a_file.read_text() == "x"


def test_uncertainty_sample_limit_is_checked_up_front(tmp_path, capsys):
    t0 = time.perf_counter()
    _one_line_error(*_run_cli(["drive", "--controller", "att-clf-image+up100000", "--checkpoint",
                               str(tmp_path / "none.pt"), "--output", str(tmp_path / "x.gif")], capsys),
                    "drive", "100000")
    _one_line_error(*_run_cli(["reproduce", "--preset", "tiny", "--uncertainty-samples", "100000",
                               "--output", str(tmp_path / "rep")], capsys), "reproduce", "100000")
    assert time.perf_counter() - t0 < 5
    assert not (tmp_path / "rep").exists() and not (tmp_path / "x.gif").exists()


def test_report_refuses_an_empty_folder_and_corrupt_results(tmp_path, capsys):
    _one_line_error(*_run_cli(["report", str(tmp_path)], capsys), "report", "results.json", "not found")
    (tmp_path / "results.json").write_text('{"controllers": {')
    _one_line_error(*_run_cli(["report", str(tmp_path)], capsys), "report", "unreadable")
    (tmp_path / "results.json").write_text('[1, 2]')
    _one_line_error(*_run_cli(["report", str(tmp_path)], capsys), "report", "controllers")
    (tmp_path / "results.json").write_text('{"controllers": {}}')
    (tmp_path / "results_sun-glare.json").write_text('{"contr')
    _one_line_error(*_run_cli(["report", str(tmp_path)], capsys), "report", "results_sun-glare.json")
    _one_line_error(*_run_cli(["report", str(tmp_path / "absent")], capsys), "report", "absent")
    assert not (tmp_path / "report.html").exists()


def test_train_mistakes_are_one_line(tmp_path, capsys):
    _one_line_error(*_run_cli(["train", "--data", str(tmp_path / "no-data"), "--output", str(tmp_path / "t")],
                              capsys), "train", "no-data")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "last.pt").write_bytes(b"x")
    _one_line_error(*_run_cli(["train", "--data", "synthetic", "--output", str(tmp_path / "t")], capsys), "train",
                    "last.pt")


# ---------------------------------------------------------------------------- reproduce run folders


def test_reproduce_resumes_its_folder_under_any_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = ReproduceConfig(preset="tiny", output="runs/x")
    cfg.run_dir.mkdir(parents=True)
    Stages(cfg.run_dir, cfg)
    for output in ("./runs/x/", str(tmp_path / "runs" / "x"), "runs//x"):
        Stages(Path(output), replace(cfg, output=output))
    Stages(cfg.run_dir, replace(cfg, workers=7))  # the worker count cannot change a number
    shutil.move("runs/x", "moved")
    Stages(Path("moved"), replace(cfg, output="moved"))
    with pytest.raises(UserError, match=r"episodes: 3 here, 0 in the run folder") as info:
        Stages(Path("moved"), replace(cfg, output="moved", episodes=3))
    assert "workers" not in str(info.value)
    assert json.loads(Path("moved/stages.json").read_text())["config"]["episodes"] == 0


def test_reproduce_writes_nothing_for_an_invalid_config(tmp_path, capsys):
    out = tmp_path / "rep"
    _one_line_error(*_run_cli(["reproduce", "--preset", "tiny", "--steps", "0", "--output", str(out)], capsys),
                    "reproduce", "steps")
    assert not out.exists()


def test_one_reproduce_per_run_folder(tmp_path, capsys):
    out = tmp_path / "rep"
    with run_lock(out, "attclf reproduce"):
        _one_line_error(*_run_cli(["reproduce", "--preset", "tiny", "--workers", "0", "--output", str(out)], capsys),
                        "reproduce", "in use by another attclf reproduce (pid ")
    assert not (out / "stages.json").exists()


# ---------------------------------------------------------------------------- one line, bounds


@pytest.mark.parametrize(("args", "flag"), [
    (["train", "--epochs", "x"], "--epochs"),
    (["generate", "--steps", "1.5"], "--steps"),
    (["evaluate", "--episodes", "many"], "--episodes"),
    (["reproduce", "--workers", "two"], "--workers"),
    (["train", "--preset", "huge"], "--preset"),
    (["demo", "--dt", "fast"], "--dt"),
])
def test_a_wrong_type_flag_is_one_line_naming_the_flag(args, flag, capsys):
    rc = cli.main(args)
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"attclf {args[0]}: error: {flag}: "), lines[0]


def test_an_unreadable_checkpoint_is_one_line_naming_the_file(tmp_path, capsys):
    import torch

    ckpt = tmp_path / "evil.pt"
    torch.save({"format": "attclf-policy", "payload": Path("x")}, ckpt)  # an object weights_only refuses
    _one_line_error(*_run_cli(["export", str(ckpt), "--output", str(tmp_path / "e")], capsys), "export",
                    str(ckpt), "weights_only")
    (tmp_path / "junk.pt").write_bytes(b"\x80\x02not a zip")
    _one_line_error(*_run_cli(["export", str(tmp_path / "junk.pt"), "--output", str(tmp_path / "e")], capsys),
                    "export", "junk.pt", "not a readable attclf policy checkpoint")


def test_work_size_flags_are_bounded(tmp_path, capsys):
    _one_line_error(*_run_cli(["contact-sheet", "--out", str(tmp_path / "noext")], capsys), "contact-sheet",
                    "noext", ".png")
    _one_line_error(*_run_cli(["contact-sheet", "--rows", "200", "--cols", "200", "--out", str(tmp_path / "s.png")],
                              capsys), "contact-sheet", "40000", "400")
    _one_line_error(*_run_cli(["demo", "--dt", "10", "--output", str(tmp_path / "d")], capsys), "demo",
                    "dt must be in (0, 0.2]")
    _one_line_error(*_run_cli(["train", "--data", "synthetic", "--threads", "1000", "--output", str(tmp_path / "t")],
                              capsys), "train", "--threads 1000", "--force-threads")
    _one_line_error(*_run_cli(["export", str(tmp_path / "x.pt"), "--frames", "100000", "--output",
                               str(tmp_path / "e")], capsys), "export", "--frames 100000")
    assert not any(tmp_path.iterdir())


def test_synthetic_frames_obey_the_policy_image_size_check(tmp_path, capsys):
    _one_line_error(*_run_cli(["train", "--data", "synthetic", "--policy.backbone.width", "80", "--synthetic.episodes",
                               "3", "--synthetic.episode-len", "8", "--output", str(tmp_path / "t"), "--progress",
                               "false"], capsys), "train",
                    "(3, 64, 160)", "(3, 64, 80)")
    assert not (tmp_path / "t" / "last.pt").exists()


def test_presets_record_their_effective_steps():
    from attclf.experiments.stages import config_difference

    tiny = ReproduceConfig(preset="tiny")
    assert tiny.steps == tiny.suite_steps == 20 and ReproduceConfig(preset="demo").steps == 300
    assert ReproduceConfig(preset="tiny", steps=30).suite_steps == 30  # a given --steps is honoured
    from dataclasses import asdict

    assert config_difference(asdict(tiny), asdict(ReproduceConfig(preset="tiny", steps=20))) == []
    assert config_difference(asdict(ReproduceConfig(preset="tiny", steps=50)), asdict(tiny)) == [
        "steps: 50 here, 20 in the run folder"]
