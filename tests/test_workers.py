"""attclf.workers outside faults (tests/faults/test_workers.py kills workers and parents): the
in-process path undoes what a worker initialiser sets; Ray addresses are parsed for the probe."""

from __future__ import annotations

import torch

from attclf import workers

_STATE: dict = {}


def _init(threads: int) -> None:
    torch.set_num_threads(threads)
    _STATE["up"] = True


def test_in_process_restores_threads_and_clears_state():
    before = torch.get_num_threads()
    with workers.in_process(_init, (1,), _STATE.clear):
        assert torch.get_num_threads() == 1 and _STATE == {"up": True}
    assert torch.get_num_threads() == before and _STATE == {}


def test_ray_addresses():
    assert workers._ray_host_port("ray://head:10001") == ("head", 10001)
    assert workers._ray_host_port("10.0.0.1:6379") == ("10.0.0.1", 6379)
    assert workers._ray_host_port("auto") is None
    assert workers._ray_host_port("ray://[::1]:10001") == ("::1", 10001)


def test_the_evaluation_package_reexports_the_pool_errors():
    from attclf.evaluation import BACKENDS, WorkerError

    assert WorkerError is workers.WorkerError and BACKENDS == workers.BACKENDS
