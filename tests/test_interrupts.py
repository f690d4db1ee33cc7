"""Ctrl-C held back while native code runs (attclf.interrupts)."""

from __future__ import annotations

import signal

import pytest

from attclf.interrupts import deferred_first_call, interrupts_deferred


@pytest.fixture(autouse=True)
def _python_sigint_handler():
    """Python's own SIGINT handler for each test: a process started in the background by a
    shell without job control inherits SIGINT ignored, and then no Ctrl-C reaches Python."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


class _Dispatcher:
    """Stands in for a numba dispatcher: ``overloads`` fills on the first call, which is
    interrupted the way a Ctrl-C during a compile would be."""

    def __init__(self) -> None:
        self.overloads: dict = {}
        self.finished = 0

    def __call__(self, x: int) -> int:
        signal.raise_signal(signal.SIGINT)
        self.overloads["sig"] = True
        self.finished += 1
        return x + 1


def test_the_first_call_finishes_and_the_interrupt_follows():
    f = _Dispatcher()
    call = deferred_first_call(f)
    with pytest.raises(KeyboardInterrupt):
        call(1)
    assert f.finished == 1  # the compile was not cut short, and the interrupt was not lost


def test_later_calls_are_not_deferred():
    f = _Dispatcher()
    f.overloads["sig"] = True
    with pytest.raises(KeyboardInterrupt):
        deferred_first_call(f)(1)
    assert f.finished == 0


def test_nothing_is_held_back_after_the_block():
    with interrupts_deferred():
        pass
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)
