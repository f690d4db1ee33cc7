"""Closed-loop evaluation over a fixed held-out suite (paper Sec. 5.3-5.4); see docs/evaluation.md.

* :mod:`~attclf.evaluation.suite`: :class:`SuiteConfig` (episodes, seeds, dt, scenarios);
* :mod:`~attclf.evaluation.controllers`: :class:`ControllerSpec` (a named factory), parsing,
  checking, building;
* :mod:`~attclf.evaluation.wrappers`: the uncertainty-propagation and oracle-probe wrappers;
* :mod:`~attclf.evaluation.episode`: one closed-loop episode in the simulator (the reference);
* :mod:`~attclf.evaluation.lockstep`: many episodes side by side (batched render, network, QP);
* :mod:`~attclf.evaluation.rollout`: closed-loop rollouts on the car model alone (no camera);
* :mod:`~attclf.evaluation.metrics`, :mod:`~attclf.evaluation.smoothness`: what is measured;
* :mod:`~attclf.evaluation.runner`: :func:`evaluate` (controllers as objects), tasks, resume;
* :mod:`~attclf.evaluation.results`: results.json assembled, written, read, printed;
* :mod:`~attclf.evaluation.sidecar`: the resume sidecar's rows, checked on read;
* :mod:`attclf.workers` (below this package, shared with data generation): the supervised
  local process pool or Ray; ``BACKENDS`` and ``WorkerError`` are re-exported here.

Names are imported on first use. Controller names, policy kinds and variants are those of
:mod:`attclf.methods`.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "attclf.workers": ("BACKENDS", "WorkerError"),
    "controllers": ("DEFAULT_UP_SAMPLES", "ControllerSpec", "EvaluationError", "build_controller", "check_specs",
                    "parse_controllers"),
    "episode": ("make_env", "run_episode"),
    "lockstep": ("batched", "run_lockstep"),
    "metrics": ("deviation_auc", "deviation_curve", "lambda_grid", "step_deviation", "summarize"),
    "runner": ("EvaluateConfig", "evaluate", "format_table", "partial_path_for", "read_results", "write_results"),
    "smoothness": ("SmoothnessMetrics", "control_smoothness"),
    "suite": ("HELDOUT_SEED", "SCENARIOS", "SuiteConfig"),
    "wrappers": ("OracleController", "UncertaintyController"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'attclf.evaluation' has no attribute {name!r}")
    module = _WHERE[name]
    value = getattr(importlib.import_module(module if "." in module else f"attclf.evaluation.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
