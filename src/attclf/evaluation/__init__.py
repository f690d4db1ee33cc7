"""Closed-loop evaluation over a fixed held-out suite (paper Sec. 5.3-5.4); see docs/evaluation.md.

* :mod:`~attclf.evaluation.suite`: :class:`SuiteConfig` (episodes, seeds, scenarios);
* :mod:`~attclf.evaluation.controllers`: controller names, :class:`ControllerSpec`, building;
* :mod:`~attclf.evaluation.metrics`: deviation curve, AUC, per-controller summary;
* :mod:`~attclf.evaluation.runner`: episodes, the process pool, resume, results.json.
"""

from attclf.evaluation.controllers import (CONTROLLER_NAMES, DEFAULT_UP_SAMPLES, ControllerSpec, EvaluationError,
                                           UncertaintyController, build_controller, check_specs, parse_controllers)
from attclf.evaluation.metrics import deviation_auc, deviation_curve, lambda_grid, step_deviation, summarize
from attclf.evaluation.runner import (evaluate_controllers, make_env, partial_path_for, read_results, run_episode,
                                      write_results)
from attclf.evaluation.suite import HELDOUT_SEED, SCENARIOS, SuiteConfig

__all__ = [
    "CONTROLLER_NAMES", "DEFAULT_UP_SAMPLES", "ControllerSpec", "EvaluationError", "UncertaintyController",
    "build_controller", "check_specs", "parse_controllers", "deviation_auc", "deviation_curve", "lambda_grid",
    "step_deviation", "summarize", "evaluate_controllers", "make_env", "partial_path_for", "read_results",
    "run_episode", "write_results", "HELDOUT_SEED", "SCENARIOS", "SuiteConfig",
]
