"""attclf.workers on Ray (a local instance with 2 CPUs, one per module): the same
dataset and the same results.json as a run in this process, which the local process pool
matches too (tests/evaluation/test_runner.py, tests/data/test_generation.py); failures as
one-line errors."""

from __future__ import annotations

import dataclasses
import math
import os

import h5py
import numpy as np
import pytest
import ray

from attclf.data import generate, tiny_preset
from attclf.data.schema import FRAME_DATASETS
from attclf.evaluation import EvaluateConfig, SuiteConfig, WorkerError, evaluate, parse_controllers
from attclf.workers import run_tasks

TIMING = ("inference_ms_median", "inference_ms_p95")

# One Ray instance at a time on the machine: every test here runs on one xdist worker
# (``make test`` distributes with ``--dist loadgroup``), which owns the module's instance.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module")
def ray_session():
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield
    ray.shutdown()


def _frames(folder) -> dict:
    out = {}
    for path in sorted(folder.glob("chunk-*.h5")):
        with h5py.File(path, "r") as f:
            for key in [*FRAME_DATASETS, "episodes/id", "episodes/seed", "episodes/scene"]:
                if key != "status/solve_ms":  # a timing
                    out[(path.name, key)] = f[key][()]
    return out


def test_ray_gives_the_same_dataset_as_local_workers(ray_session, tmp_path):
    base = dataclasses.replace(tiny_preset(), episodes=3, steps=5, workers=1, progress=False)
    local = generate(dataclasses.replace(base, output=str(tmp_path / "local")))
    remote = generate(dataclasses.replace(base, output=str(tmp_path / "ray"), backend="ray", workers=2))
    assert remote.total_frames == local.total_frames == 15
    a, b = _frames(tmp_path / "local"), _frames(tmp_path / "ray")
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=str(key))
    # The same resume: a local rerun finds the Ray-made folder complete.
    assert generate(dataclasses.replace(base, output=str(tmp_path / "ray"))).new == []


def test_ray_gives_the_same_results_as_local_workers(ray_session):
    suite = SuiteConfig(episodes=4, steps=6)  # the CLF-QP in two lockstep chunks, the NMPC per episode
    specs = parse_controllers(["clf", "nmpc"])
    runs = [evaluate(specs, suite, EvaluateConfig(output="", workers=workers, progress=False, record_episodes=1,
                                                  backend=backend)) for backend, workers in (("local", 1), ("ray", 2))]
    for r in runs:
        for c in r["controllers"].values():
            for k in TIMING:
                c.pop(k)
    assert runs[0]["controllers"] == runs[1]["controllers"]


def test_ray_failures_are_one_line_errors(ray_session):
    with pytest.raises(WorkerError, match="a worker failed to start: ValueError: math domain error"):
        run_tasks(abs, [1, 2], init=math.sqrt, init_args=(-1.0,), workers=2, on_result=lambda t, r: None,
                  backend="ray")
    with pytest.raises(WorkerError, match="a Ray worker died running task 3"):
        run_tasks(os._exit, [3], init=abs, init_args=(1,), workers=2, on_result=lambda t, r: None, backend="ray")
