"""Supervised worker pools for data generation, training and evaluation: a local process pool or Ray.

:func:`run_tasks` runs ``fn(task)`` for every task on workers that first ran
``init(*init_args)``, and hands each result to ``on_result(task, result)`` in the calling
process as it arrives (in any order). The callers make every result a function of its task
alone, so both backends give the same outputs bit for bit.

Supervision: a worker whose ``init`` raises does not start over; its first task reports the
error and the run ends (:class:`WorkerError`). A worker that dies (``kill -9``, the
out-of-memory killer) ends the run with a :class:`WorkerError` naming the signal or exit code.
Nothing is retried or respawned; what ``on_result`` saw is kept by the caller, so a rerun
resumes. Ray tasks run with ``max_retries=0`` for the same reason.

No orphans: a local worker asks the kernel for SIGKILL when its parent dies
(``prctl(PR_SET_PDEATHSIG)`` on Linux) and also watches its parent's pid from a thread, so a
``kill -9`` of the run takes its workers with it within about a second. A Ray cluster address
is probed (a bounded connect and HTTP/2 handshake) before ``ray.init``, so an unreachable ``--address`` is
one line after at most :data:`RAY_CONNECT_TIMEOUT_S` instead of a hang.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import ctypes
import functools
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Literal, get_args

from attclf.errors import UserError

__all__ = ["BACKENDS", "RAY_CONNECT_TIMEOUT_S", "Backend", "WorkerError", "check_backend", "in_process",
           "run_tasks"]

#: Seconds a connection to a Ray cluster (``--address host:port``) may take to open.
RAY_CONNECT_TIMEOUT_S = 10.0
#: How often a worker's watchdog looks at its parent's pid [s].
_WATCH_S = 0.5
_PR_SET_PDEATHSIG = 1

Backend = Literal["local", "ray"]
BACKENDS: tuple[str, ...] = get_args(Backend)


class WorkerError(UserError):
    """A worker process failed to start, died, or a task failed in it; finished work is kept."""


def check_backend(backend: str, address: str | None) -> None:
    """``ValueError`` for an unknown backend or an address without Ray; an ``ImportError``
    turned into :class:`WorkerError` when Ray is asked for but not installed."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if address and backend != "ray":
        raise ValueError(f"--address {address!r} needs --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as exc:
            raise WorkerError(f"--backend ray needs the ray package ({exc}); pip install 'attclf[ray]'") from exc


# ------------------------------------------------------------------------ in the worker

_INIT: dict[str, Any] = {}


def _die_with_parent(parent: int) -> None:
    """SIGKILL this process when ``parent``, the process that started it, dies: the kernel's
    parent-death signal where there is one, and a watchdog thread on the parent's pid
    everywhere (the signal follows the parent *thread*, the pid check the process)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # orphaned before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_WATCH_S)
        os._exit(1)

    threading.Thread(target=watch, name="attclf-parent-watchdog", daemon=True).start()


def _local_init(init: Callable, init_args: tuple, token: str, parent: int) -> None:
    _die_with_parent(parent)
    _guarded_init(init, init_args, token)


def _guarded_init(init: Callable, init_args: tuple, token: str) -> None:
    _INIT.clear()
    try:
        init(*init_args)
    except BaseException as exc:
        _INIT["error"] = f"{type(exc).__name__}: {exc}"
    _INIT["token"] = token


def _guarded_call(fn: Callable, task: Any) -> Any:
    if "error" in _INIT:
        raise WorkerError(f"a worker failed to start: {_INIT['error']}")
    return fn(task)


def _ray_call(fn: Callable, init: Callable, init_args: tuple, token: str, task: Any) -> Any:
    # Ray reuses worker processes across tasks: initialise once per run (token).
    if _INIT.get("token") != token:
        _guarded_init(init, init_args, token)
    return _guarded_call(fn, task)


# ------------------------------------------------------------------------ in the parent

def _task_error(exc: BaseException, name: str) -> UserError:
    if isinstance(exc, UserError):
        return exc
    return WorkerError(f"{name} failed in a worker: {type(exc).__name__}: {exc}")


def _death(codes: Iterable[int | None]) -> str:
    codes = [c for c in codes if c not in (None, 0)]
    # The pool terminates the survivors (SIGTERM) once one died: name the first other cause.
    first = next((c for c in codes if c != -signal.SIGTERM), codes[0] if codes else None)
    if first is None:
        return "exit status unknown"
    if first < 0:
        name = signal.Signals(-first).name
        hint = " (as the out-of-memory killer does)" if -first == signal.SIGKILL else ""
        return f"killed by {name}{hint}"
    return f"exit code {first}"


def _exit_codes(procs: list, timeout: float = 5.0) -> list[int | None]:
    """The exit codes of ``procs``, waiting up to ``timeout`` seconds for each: the pool's own
    thread may be reaping a dead worker at this moment, and until it has, the exit code reads
    as None (and a SIGTERM the pool sent a survivor would be taken for the cause)."""
    deadline = time.monotonic() + timeout
    for p in procs:
        while p.exitcode is None and time.monotonic() < deadline:
            p.join(timeout=0.05)
    return [p.exitcode for p in procs]


def run_tasks(fn: Callable[[Any], Any], tasks: list, *, init: Callable, init_args: tuple, workers: int,
              on_result: Callable[[Any, Any], None], backend: Backend = "local", address: str | None = None,
              poll: Callable[[], None] | None = None, what: str = "task",
              label: Callable[[Any], str] | None = None) -> None:
    """Run ``fn(task)`` for ``tasks`` on ``workers`` supervised workers (see the module docstring).

    Args:
        fn, init: module-level functions (they are pickled by reference).
        init_args: picklable arguments of ``init``, sent once per worker.
        workers: worker processes (local) or CPUs of a fresh local Ray instance; with
            ``address`` the cluster decides.
        on_result: called in this process with ``(task, result)`` as results arrive.
        backend: ``local`` (a spawned :class:`concurrent.futures.ProcessPoolExecutor`) or ``ray``.
        address: an existing Ray cluster (``ray://host:port`` or ``auto``); None starts a local one.
        poll: called about every 0.2 s while waiting (progress bars).
        what: the task's noun in messages (``chunk``, ``episode``).
        label: a task's name in messages (default ``f"{what} {task!r}"``).

    Raises:
        WorkerError: a worker failed to start or died, or a task raised (a task's
            :class:`UserError` is raised as it is).
    """
    check_backend(backend, address)
    if not tasks:
        return
    name = label or (lambda task: f"{what} {task!r}")
    if backend == "ray":
        _run_ray(fn, tasks, init, init_args, workers, address, on_result, poll, what, name)
    else:
        _run_local(fn, tasks, init, init_args, workers, on_result, poll, what, name)


def _run_local(fn, tasks, init, init_args, workers, on_result, poll, what, name) -> None:
    ctx = mp.get_context("spawn")  # fork after torch/CasADi initialised threads can deadlock
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_local_init,
                                  initargs=(init, init_args, uuid.uuid4().hex, os.getpid()))
    call = functools.partial(_guarded_call, fn)
    futures: dict[cf.Future, Any] = {}
    procs: list = []
    done = 0
    finished_all = False
    try:
        futures = {pool.submit(call, task): task for task in tasks}
        # Kept here: the pool forgets a process once it is gone, and its exit code with it.
        procs = list(getattr(pool, "_processes", {}).values())
        pending = set(futures)
        while pending:
            finished, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            if poll is not None:
                poll()
            for fut in finished:
                try:
                    result = fut.result()
                except BrokenProcessPool as exc:
                    codes = _exit_codes(procs)
                    raise WorkerError(f"a worker process died ({_death(codes)}); {done} of {len(tasks)} {what}s "
                                      f"finished and are kept; rerun the same command to resume") from exc
                except Exception as exc:
                    raise _task_error(exc, name(futures[fut])) from exc
                on_result(futures[fut], result)
                done += 1
        finished_all = True
    finally:
        for fut in futures:
            fut.cancel()
        if not finished_all:
            # Our own children only: a task still running when the run ends (error, Ctrl-C)
            # stops now. After a complete run the workers exit on their own instead, running
            # their finalizers (a SIGTERM would leak the semaphores they registered).
            for proc in procs or list(getattr(pool, "_processes", {}).values()):
                if proc.is_alive():
                    proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


def _ray_host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``ray://host:port`` or ``host:port``; None for ``auto`` and the like."""
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]") or "127.0.0.1", int(port)


#: An HTTP/2 client preface and an empty SETTINGS frame: Ray's endpoints (GCS, Ray Client)
#: are gRPC servers, which answer with a SETTINGS frame of their own.
_H2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
_H2_SETTINGS = 0x04


def _probe_ray(address: str, timeout: float | None = None) -> None:
    """:class:`WorkerError` unless a gRPC (HTTP/2) server answers at ``address`` within
    ``timeout`` seconds: ``ray.init`` itself retries an unreachable address for minutes, and a
    bare TCP connect is not proof (a proxy may accept any connection)."""
    hp = _ray_host_port(address)
    if hp is None:
        return
    timeout = RAY_CONNECT_TIMEOUT_S if timeout is None else timeout
    deadline = time.monotonic() + timeout
    reason = ""
    try:
        with socket.create_connection(hp, timeout=timeout) as sock:
            sock.settimeout(max(deadline - time.monotonic(), 0.01))
            sock.sendall(_H2_HELLO)
            head = b""
            while len(head) < 9:
                part = sock.recv(9 - len(head))
                if not part:
                    break
                head += part
        if len(head) < 9:
            reason = "the connection was closed without an answer"
        elif head[3] != _H2_SETTINGS:
            reason = "the server there does not speak gRPC"
    except TimeoutError:
        reason = "no answer"
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
    if reason:
        raise WorkerError(f"could not reach the Ray cluster at {address!r} within {timeout:g} s ({reason}); "
                          f"check --address")


def _bounded(call: Callable[[], Any], timeout: float, what: str) -> Any:
    """``call()`` on a daemon thread, waited for at most ``timeout`` seconds: a connection that
    hangs (a proxy that accepts anything, a half-open cluster) is :class:`WorkerError` ``what``
    instead of a hang. A call that never returns is left behind on its daemon thread."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = call()
        except BaseException as exc:
            out["error"] = exc

    thread = threading.Thread(target=run, name="attclf-bounded-call", daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        raise WorkerError(f"{what} within {timeout:g} s; check --address")
    if "error" in out:
        raise out["error"]
    return out.get("value")


@contextlib.contextmanager
def in_process(init: Callable, init_args: tuple, teardown: Callable[[], None]) -> Iterator[None]:
    """Run ``init(*init_args)`` in this process for the ``with`` body, as a worker would, and
    undo it afterwards: ``teardown()`` (which clears the caller's worker state) and torch's
    intra-op thread count, which a worker initialiser may set."""
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        init(*init_args)
        yield
    finally:
        teardown()
        torch = sys.modules.get("torch")
        if torch is not None and threads is not None:
            torch.set_num_threads(threads)


def _run_ray(fn, tasks, init, init_args, workers, address, on_result, poll, what, name) -> None:
    import ray
    from ray import exceptions as rx

    started = not ray.is_initialized()
    if started and address:
        _probe_ray(address)
    if started:
        opts: dict[str, Any] = dict(include_dashboard=False, configure_logging=False, log_to_driver=False)
        try:
            if address:
                _bounded(lambda: ray.init(address=address, **opts), 3 * RAY_CONNECT_TIMEOUT_S,
                         f"no answer from the Ray cluster at {address!r}")
            else:
                ray.init(num_cpus=workers, **opts)
        except WorkerError:
            raise
        except Exception as exc:
            where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
            raise WorkerError(f"could not start or reach {where}: {type(exc).__name__}: {exc}") from exc
    refs: dict[Any, Any] = {}
    done = 0
    try:
        remote = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(_ray_call)
        args_ref, token = ray.put(init_args), uuid.uuid4().hex
        refs = {remote.remote(fn, init, args_ref, token, task): task for task in tasks}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=0.2)
            if poll is not None:
                poll()
            for ref in ready:
                try:
                    result = ray.get(ref)
                except rx.RayTaskError as exc:
                    cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                    raise _task_error(cause, name(refs[ref])) from exc
                except rx.RayError as exc:  # worker crashed, node died, out of memory, ...
                    raise WorkerError(f"a Ray worker died running {name(refs[ref])} ({type(exc).__name__}); "
                                      f"{done} of {len(tasks)} {what}s finished and are kept; rerun the same "
                                      f"command to resume") from exc
                on_result(refs[ref], result)
                done += 1
    finally:
        for ref in refs:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
