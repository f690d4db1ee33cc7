"""Supervised workers: a worker that dies or cannot start ends `generate` / `evaluate` with one
line naming what happened, finished work is kept and the rerun resumes; configs are checked
before any worker starts."""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from attclf.commands.generate import main as generate_main
from attclf.control.clf_qp import CLFQPConfig, CLFQPController
from attclf.evaluation import EvaluateConfig, SuiteConfig, WorkerError, evaluate, runner
from attclf.workers import run_tasks

GEN = ["--preset", "tiny", "--episodes", "4", "--steps", "6", "--episodes-per-chunk", "1", "--progress", "false"]


class Mortal(CLFQPController):
    """The classical CLF-QP, except that its process dies of SIGKILL (as under the out-of-memory
    killer) when it starts episode ``seed`` while the file ``flag`` exists."""

    def __init__(self, seed: int, flag: Path) -> None:
        super().__init__(CLFQPConfig())
        self.deadly_seed, self.flag = seed, str(flag)

    def describe(self) -> dict:
        return {"kind": "mortal"}

    def reseed(self, seed: int) -> None:
        if seed == self.deadly_seed and os.path.exists(self.flag):
            time.sleep(2.0)  # the other episodes finish first
            os.kill(os.getpid(), signal.SIGKILL)


def test_worker_that_fails_to_start_ends_the_run_without_respawning():
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match="a worker failed to start: ValueError: math domain error"):
        run_tasks(abs, [1, 2, 3], init=math.sqrt, init_args=(-1.0,), workers=2, on_result=lambda t, r: None)
    assert time.monotonic() - t0 < 60
    with pytest.raises(WorkerError, match=r"^task -1.0 failed in a worker: ValueError: math domain error$"):
        run_tasks(math.sqrt, [-1.0], init=abs, init_args=(1,), workers=1, on_result=lambda t, r: None)


def test_generate_config_is_checked_before_any_worker_or_manifest(tmp_path, capsys):
    out = tmp_path / "data"
    assert generate_main(GEN + ["--workers", "2", "--d0-max", "nan", "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "d0_max" in err and "nan" in err
    assert not out.exists()  # no manifest: the corrected rerun is not refused
    assert generate_main(GEN + ["--episodes", "1", "--workers", "1", "--output", str(out)]) == 0
    capsys.readouterr()
    (tmp_path / "file").write_text("x")
    assert generate_main(GEN + ["--workers", "2", "--output", str(tmp_path / "file" / "data")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def _workers_of(pid: int) -> list[int]:
    out = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        if b"spawn_main" in cmdline:
            out.append(int(child))
    return out


def test_generate_worker_killed_is_one_line_and_the_rerun_resumes(tmp_path, capsys):
    out = tmp_path / "data"
    killed: list[int] = []
    finished = threading.Event()

    def killer() -> None:  # kill -9 one worker once the first chunk is committed
        while not (killed or finished.is_set()):
            if list(out.glob("chunk-*.h5")):
                victims = _workers_of(os.getpid())
                if victims:
                    os.kill(victims[0], signal.SIGKILL)
                    killed.append(victims[0])
            time.sleep(0.02)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    code = generate_main(GEN + ["--workers", "2", "--output", str(out)])
    finished.set()
    thread.join()
    err = capsys.readouterr().err.strip()
    if code == 0:
        pytest.skip("the run finished before the kill reached a worker")
    assert code == 2 and killed
    lines = err.splitlines()
    assert len(lines) == 1 and "worker process died (killed by SIGKILL" in lines[0] and "resume" in lines[0]
    done = len(list(out.glob("chunk-*.h5")))
    assert generate_main(GEN + ["--workers", "1", "--output", str(out)]) == 0
    assert len(list(out.glob("chunk-*.h5"))) == 4 and done >= 1 and not list(out.glob("*.tmp"))


def test_evaluate_worker_killed_keeps_finished_episodes_and_resumes(tmp_path, monkeypatch):
    suite = SuiteConfig(episodes=4, steps=3)
    flag, out = tmp_path / "die", tmp_path / "results.json"
    flag.touch()
    mortal = Mortal(suite.seeds[-1], flag)
    with pytest.raises(WorkerError, match=r"worker process died \(killed by SIGKILL"):
        evaluate({"m": mortal}, suite, EvaluateConfig(output=str(out), workers=2, progress=False))
    kept = runner.partial_path_for(out).read_text().splitlines()
    assert len(kept) == 3 and not out.exists()
    flag.unlink()
    ran = []
    episode = runner.run_episode
    monkeypatch.setattr(runner, "run_episode", lambda c, e, seed, **kw: ran.append(seed) or episode(c, e, seed, **kw))
    again = evaluate({"m": mortal}, suite, EvaluateConfig(output=str(out), workers=1, progress=False))
    assert ran == [suite.seeds[-1]]
    monkeypatch.undo()
    fresh = evaluate({"m": CLFQPController(CLFQPConfig())}, suite, EvaluateConfig(output="", workers=1, progress=False))
    assert again["controllers"]["m"]["episodes"] == fresh["controllers"]["m"]["episodes"]
