"""Ctrl-C that native code would lose: SIGINT held back while a library runs, delivered after.

CasADi runs Python's signal handlers from inside a solve or a build and then clears the
``KeyboardInterrupt`` they raise; LLVM calls back into Python while numba compiles or loads
its cache, and an exception raised in such a callback is printed and dropped. Either way the
interrupt is lost and the command runs on. :func:`interrupts_deferred` lets only a flag be set
there and runs the previous handler once the library has returned.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT back inside the block and deliver it afterwards: the handler only records
    the signal, the previous handler runs once the block has returned. Outside the main thread,
    or where SIGINT is ignored or left to the OS, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if not callable(previous):
        yield
        return
    pending: list = []
    signal.signal(signal.SIGINT, lambda signum, frame: pending.append(frame))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if pending:
        previous(signal.SIGINT, pending[0])


def deferred_first_call(dispatcher: Any) -> Callable[..., Any]:
    """``dispatcher`` (a numba ``njit`` function) called with SIGINT deferred until it holds a
    compiled signature: numba compiles, or loads its cache, on the first call. Later calls go
    straight through, so the hot path pays one dictionary check, not a handler swap."""

    def call(*args: Any) -> Any:
        if dispatcher.overloads:
            return dispatcher(*args)
        with interrupts_deferred():
            return dispatcher(*args)

    return call
