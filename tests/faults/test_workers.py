"""Supervised workers: a worker that dies or cannot start ends `generate` / `evaluate` with one
line naming what happened, finished work is kept and the rerun resumes; configs are checked
before any worker starts."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from attclf.commands.generate import main as generate_main
from attclf.control.clf_qp import CLFQPConfig, CLFQPController
from attclf.evaluation import EvaluateConfig, SuiteConfig, WorkerError, evaluate, runner
from attclf.workers import run_tasks

SRC = Path(__file__).parents[2] / "src"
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


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _workers_of(pid: int) -> list[int]:
    return [c for c in _children(pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status  # a zombie has exited; only its exit status is left


POOL_SCRIPT = """
import multiprocessing as mp, sys, time
from attclf.workers import run_tasks

_KEPT = []


def init():  # a worker that holds a semaphore, as tqdm's lock does in every worker with a bar
    _KEPT.append(mp.get_context("spawn").Lock())


if __name__ == "__main__":
    seconds = float(sys.argv[1])
    run_tasks(time.sleep, [seconds] * 4, init=init, init_args=(), workers=2, on_result=lambda t, r: None)
    print("done", flush=True)
"""


def _pool_script(tmp_path: Path, seconds: float) -> subprocess.Popen:
    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.Popen([sys.executable, str(script), str(seconds)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_a_complete_run_leaks_no_semaphore(tmp_path):
    proc = _pool_script(tmp_path, 0.0)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and out.strip() == "done", err
    assert "leaked semaphore" not in err, err


def test_workers_die_with_a_killed_parent(tmp_path):
    proc = _pool_script(tmp_path, 60.0)
    try:
        deadline = time.monotonic() + 60
        while len(_workers_of(proc.pid)) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.05)
        time.sleep(0.5)  # past the initialiser: the workers are in their 60 s task
        descendants = _children(proc.pid)  # the workers and multiprocessing's resource tracker
    finally:
        proc.kill()  # SIGKILL: no finally, no atexit in the parent
        proc.wait()
    t0 = time.monotonic()
    while any(_alive(p) for p in descendants) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    left = [p for p in descendants if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"processes {left} outlived their killed parent by 10 s"
    assert len(descendants) >= 2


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
