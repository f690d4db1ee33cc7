"""Supervised workers: a worker that dies or cannot start ends `generate` / `evaluate` with one
line naming what happened, finished work is kept and the rerun resumes; configs are checked
before any worker starts."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from attclf import workers
from attclf.atomic import stale_temps
from attclf.commands.generate import main as generate_main
from attclf.control.clf_qp import CLFQPConfig, CLFQPController
from attclf.data import generation
from attclf.evaluation import EvaluateConfig, SuiteConfig, WorkerError, evaluate, runner
from attclf.workers import _probe_ray, run_tasks

SRC = Path(__file__).parents[2] / "src"
GEN = ["--preset", "tiny", "--episodes", "4", "--steps", "6", "--episodes-per-chunk", "1", "--progress", "false"]


class Mortal(CLFQPController):
    """The classical CLF-QP, except that its process dies of SIGKILL (as under the out-of-memory
    killer) when it starts episode ``seed`` while the file ``flag`` exists, once the sidecar
    ``sidecar`` holds the ``others`` episodes of the other workers."""

    def __init__(self, seed: int, flag: Path, sidecar: Path, others: int) -> None:
        super().__init__(CLFQPConfig())
        self.deadly_seed, self.flag, self.sidecar, self.others = seed, str(flag), str(sidecar), others

    def describe(self) -> dict:
        return {"kind": "mortal"}

    def reseed(self, seed: int) -> None:
        if seed == self.deadly_seed and os.path.exists(self.flag):
            deadline = time.monotonic() + 120
            while _lines(self.sidecar) < self.others and time.monotonic() < deadline:
                time.sleep(0.02)
            os.kill(os.getpid(), signal.SIGKILL)


def _lines(path: str) -> int:
    try:
        return len(Path(path).read_text().splitlines())
    except FileNotFoundError:
        return 0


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
from attclf import workers
from attclf.workers import _probe_ray, run_tasks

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


def test_generate_worker_killed_is_one_line_and_the_rerun_resumes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "data"
    killed: list[int] = []
    real = generation.run_tasks

    def run_tasks(*args, on_result, **kwargs):
        def on_first_result(task, result):  # kill -9 a worker once the first chunk is committed
            if not killed:
                victim = _workers_of(os.getpid())[0]
                os.kill(victim, signal.SIGKILL)
                killed.append(victim)
            on_result(task, result)

        return real(*args, on_result=on_first_result, **kwargs)

    # The kill happens in the run's own process while chunks are pending: the run cannot finish first.
    monkeypatch.setattr(generation, "run_tasks", run_tasks)
    code = generate_main(GEN + ["--workers", "2", "--output", str(out)])
    monkeypatch.undo()
    err = capsys.readouterr().err.strip()
    assert code == 2 and killed
    lines = err.splitlines()
    assert len(lines) == 1 and "worker process died (killed by SIGKILL" in lines[0] and "resume" in lines[0], lines
    done = len(list(out.glob("chunk-*.h5")))
    assert generate_main(GEN + ["--workers", "1", "--output", str(out)]) == 0
    assert len(list(out.glob("chunk-*.h5"))) == 4 and 1 <= done < 4 and not stale_temps(out)


def test_evaluate_worker_killed_keeps_finished_episodes_and_resumes(tmp_path, monkeypatch):
    suite = SuiteConfig(episodes=4, steps=3)
    flag, out = tmp_path / "die", tmp_path / "results.json"
    flag.touch()
    mortal = Mortal(suite.seeds[-1], flag, runner.partial_path_for(out), suite.episodes - 1)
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


@pytest.mark.parametrize("address", ["127.0.0.1:9", "ray://127.0.0.1:9"])
def test_an_unreachable_ray_address_is_one_line_in_bounded_time(address):
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match=rf"could not reach the Ray cluster at '{address}' within 1 s") as info:
        _probe_ray(address, timeout=1.0)
    assert time.monotonic() - t0 < 5 and len(str(info.value).splitlines()) == 1


def test_run_tasks_probes_the_ray_address_before_connecting(monkeypatch):
    monkeypatch.setattr(workers, "RAY_CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(WorkerError, match=r"could not reach the Ray cluster at '127.0.0.1:9'"):
        run_tasks(abs, [1], init=abs, init_args=(1,), workers=1, on_result=lambda t, r: None, backend="ray",
                  address="127.0.0.1:9")


HANGING_SCRIPT = """
import sys, time
from attclf import workers

workers.RAY_CONNECT_TIMEOUT_S = 1.0
t0 = time.monotonic()
try:
    workers.run_tasks(abs, [1], init=abs, init_args=(1,), workers=1, on_result=lambda t, r: None,
                      backend="ray", address=sys.argv[1])
except workers.WorkerError as exc:
    print(f"{time.monotonic() - t0:.1f} {exc}")
"""


def test_a_ray_address_that_accepts_but_never_answers_is_bounded(tmp_path):
    """A listener that accepts the connection and says nothing (as a half-open host or a
    firewall's proxy does): the probe's wait is bounded; and ``ray.init`` itself would be too."""
    import socket as _socket

    server = _socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    script = tmp_path / "hang.py"
    script.write_text(HANGING_SCRIPT)
    try:
        proc = subprocess.run([sys.executable, str(script), f"ray://127.0.0.1:{server.getsockname()[1]}"],
                              env={**os.environ, "PYTHONPATH": str(SRC)}, capture_output=True, text=True, timeout=60)
    finally:
        server.close()
    lines = proc.stdout.strip().splitlines()
    assert proc.returncode == 0 and len(lines) == 1, proc.stdout + proc.stderr
    seconds, message = lines[0].split(" ", 1)
    assert float(seconds) < 10 and "within 1 s (no answer)" in message, lines


def test_a_connection_that_hangs_is_cut_at_the_bound():
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match=r"^no answer from x within 0.5 s; check --address$"):
        workers._bounded(lambda: time.sleep(30), 0.5, "no answer from x")
    assert time.monotonic() - t0 < 5
    assert workers._bounded(lambda: 7, 5.0, "x") == 7
