"""``export_policy``: write, verify and time the deployable graphs of one trained policy.

Output folder::

    policy.onnx    one ONNX graph (opset 18): the network, the CLF terms and the QP
    policy.pt2     the same step as a torch.export program (torch.export.load(...).module())
    export.json    kind, input and output names, shapes and dtypes, the checks below, the
                   source checkpoint and attclf's version

The check drives the PyTorch policy in closed loop on roads drawn from ``seed``
(:func:`attclf.export.frames.drive`), replays the recorded frames through onnxruntime, the
``.pt2`` program and the step module in eager PyTorch, each with its own LSTM memory, and
records the largest control difference and the median step time of each next to the PyTorch
policy's own step (:meth:`attclf.policies.LearnedPolicy.act`). Then it feeds the same frames
``B`` at a time for each batch size of ``ExportConfig.batches`` (each frame with the memory the
PyTorch policy started it from) to onnxruntime, the ``.pt2`` program and the PyTorch policy's
batched forward, and records each one's largest control difference and steps per second.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from attclf import atomic
from attclf.errors import UserError
from attclf.export.frames import drive
from attclf.export.step import PolicyStep, policy_step
from attclf.export.verify import (
    BatchCheck,
    Check,
    compare,
    compare_batched,
    module_runner,
    onnx_runner,
    policy_runner,
    replay,
    time_pytorch,
)
from attclf.export.writer import ONNX_OPSET, export_program, write_onnx, write_program
from attclf.policies import PolicyNet


class ExportError(UserError):
    """The exported graph does not reproduce the policy to the requested tolerance."""


@dataclass(frozen=True)
class ExportConfig:
    """How to check an export.

    Attributes:
        frames: held-out control steps replayed through every runtime.
        seed: seed of the roads of the check drive (choose one the policy was not trained on).
        episode_steps: steps per episode of the check drive (the memory restarts with each).
        tolerance: largest accepted ``|u_exported - u_pytorch|`` [m/s^2 or rad/s].
        batches: batch sizes ``B`` at which the frames are also fed ``B`` at a time.
    """

    frames: int = 200
    seed: int = 2_000_000
    episode_steps: int = 100
    tolerance: float = 1e-5
    batches: tuple[int, ...] = (1, 8, 64)

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError(f"ExportConfig.frames must be >= 1, got {self.frames}")
        if self.episode_steps < 1:
            raise ValueError(f"ExportConfig.episode_steps must be >= 1, got {self.episode_steps}")
        if not self.tolerance > 0:
            raise ValueError(f"ExportConfig.tolerance must be > 0, got {self.tolerance}")
        if any(b < 1 for b in self.batches):
            raise ValueError(f"ExportConfig.batches must be sizes >= 1, got {self.batches}")


@dataclass(frozen=True)
class ExportResult:
    """Paths written and the checks (the first is the PyTorch policy itself, difference 0);
    ``batched``: one per runtime and batch size of ``ExportConfig.batches``."""

    onnx: Path
    program: Path
    report: Path
    checks: tuple[Check, ...]
    batched: tuple[BatchCheck, ...] = ()


def _signature(step: PolicyStep) -> dict[str, dict[str, object]]:
    example = step.example_inputs(1)
    with torch.no_grad():
        out = step(*example)
    outs = out if isinstance(out, tuple) else (out,)
    spec = lambda t, batch_axis: {"shape": ["B" if i == batch_axis else n for i, n in enumerate(t.shape)],  # noqa: E731
                                  "dtype": str(t.dtype).removeprefix("torch.")}
    return {"inputs": {n: spec(t, step.batch_axes[n]) for n, t in zip(step.input_names, example)},
            "outputs": {n: spec(t, step.batch_axes[n]) for n, t in zip(step.output_names, outs)}}


def export_policy(net: PolicyNet, output: str | Path, config: ExportConfig = ExportConfig(),
                  source: str | None = None) -> ExportResult:
    """Export ``net`` into folder ``output`` and check it (see the module docstring).

    Raises:
        ExportError: some runtime's control differs from the PyTorch policy's by more than
            ``config.tolerance`` (the files stay, for inspection).
    """
    from attclf.policies.checkpoint import code_version

    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    step = policy_step(net)
    program = export_program(step)
    pt2 = write_program(program, output / "policy.pt2")
    onnx_path = write_onnx(step, program, output / "policy.onnx")

    # Stage-level progress on a terminal (the check drive and the replays take seconds to minutes
    # with --frames in the thousands); silent when stderr is not a terminal.
    bar = tqdm(total=4 + len(config.batches) * 3, desc="export check", unit="stage", disable=None)
    bar.set_postfix_str(f"check drive ({config.frames} frames)")
    frames = drive(net, config.frames, config.seed, config.episode_steps)
    bar.update()
    runners = {"onnxruntime": onnx_runner(onnx_path, step),
               "torch.export (.pt2)": module_runner(torch.export.load(pt2).module(), step),
               "step module (eager)": module_runner(step, step)}
    checks = [compare("pytorch policy", frames.u, time_pytorch(step, frames), frames)]
    for name, run in runners.items():
        bar.set_postfix_str(f"replay {name}")
        u, ms = replay(run, step, frames)
        checks.append(compare(name, u, ms, frames))
        bar.update()
    batched_runners = {"pytorch policy": policy_runner(step), "onnxruntime": runners["onnxruntime"],
                       "torch.export (.pt2)": runners["torch.export (.pt2)"]}
    batched = []
    for b in config.batches:
        for name, run in batched_runners.items():
            bar.set_postfix_str(f"{name} at batch {b}")
            batched.append(compare_batched(name, run, frames, b))
            bar.update()
    bar.close()

    report = output / "export.json"
    atomic.write_json(report, {
        "kind": net.kind, "onnx": onnx_path.name, "program": pt2.name, "onnx_opset": ONNX_OPSET,
        **_signature(step),
        "check": {**dataclasses.asdict(config), "frames_replayed": len(frames),
                  "episodes": int(np.sum(frames.starts)),
                  "runtimes": [{**dataclasses.asdict(c), "time_ratio": c.median_ms / checks[0].median_ms}
                               for c in checks],
                  "batched": [dataclasses.asdict(c) for c in batched]},
        "source": source, "code_version": code_version(),
    })
    candidates: list[Check | BatchCheck] = [*checks[1:], *batched]
    worst = max(candidates, key=lambda c: c.max_abs_diff)
    if worst.max_abs_diff > config.tolerance:
        at = f" at batch {worst.batch}" if isinstance(worst, BatchCheck) else ""
        raise ExportError(f"{worst.name}{at} differs from the PyTorch policy by {worst.max_abs_diff:.3g} "
                          f"(tolerance {config.tolerance:g}) over {len(frames)} frames; files kept in {output}")
    return ExportResult(onnx_path, pt2, report, tuple(checks), tuple(batched))
