"""Write a :class:`~attclf.export.step.PolicyStep` as a ``torch.export`` program and an ONNX graph.

Both are traced once, with a dynamic batch dimension (``B >= 1``) by default; the ONNX graph
is converted from the same exported program, so the two hold the same computation.
"""

from __future__ import annotations

from pathlib import Path

import torch

from attclf.export.step import PolicyStep

ONNX_OPSET = 18


def dynamic_shapes(step: PolicyStep) -> tuple[dict[int, object], ...]:
    """The batch axis of every input: axis 0 of image, sensors, state; axis 1 of h, c."""
    batch = torch.export.Dim("batch", min=1, max=4096)
    axis = {"image": 0, "sensors": 0, "state": 0, "h": 1, "c": 1}
    return tuple({axis[name]: batch} for name in step.input_names)


def export_program(step: PolicyStep, dynamic_batch: bool = True) -> torch.export.ExportedProgram:
    """``torch.export`` of one step: for any batch size (traced at batch 2), or, with
    ``dynamic_batch=False``, for batch 1 only (traces about twice as fast)."""
    example = step.example_inputs(2 if dynamic_batch else 1, torch.Generator().manual_seed(0))
    shapes = dynamic_shapes(step) if dynamic_batch else None
    with torch.no_grad():
        return torch.export.export(step, example, dynamic_shapes=shapes, strict=False)


def write_program(program: torch.export.ExportedProgram, path: str | Path) -> Path:
    """Save ``program`` as ``.pt2`` (load with ``torch.export.load(path).module()``)."""
    path = Path(path)
    torch.export.save(program, path)
    return path


def write_onnx(step: PolicyStep, program: torch.export.ExportedProgram, path: str | Path) -> Path:
    """Convert ``program`` (of ``step``) to one ONNX file (weights inside, opset 18)."""
    path = Path(path)
    onnx_program = torch.onnx.export(program, input_names=list(step.input_names),
                                     output_names=list(step.output_names), opset_version=ONNX_OPSET,
                                     dynamo=True, external_data=False, verbose=False)
    onnx_program.save(str(path), external_data=False)
    return path
