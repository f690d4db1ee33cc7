"""Write a :class:`~attclf.export.step.PolicyStep` as a ``torch.export`` program and an ONNX graph.

Both are traced once with a dynamic batch axis (:meth:`PolicyStep.dynamic_shapes`), so one
graph runs one car's control loop (batch 1) or many at once; the ONNX graph is converted from
the same exported program, so the two hold the same computation.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import torch

from attclf import atomic
from attclf.export.step import PolicyStep

ONNX_OPSET = 18


def export_program(step: PolicyStep) -> torch.export.ExportedProgram:
    """``torch.export`` of one step of ``B`` cars, ``B`` dynamic (inputs ``(B, ...)``, memory
    ``(1, B, L)``); traced at B = 2, since torch.export fixes a dimension that is 1 in the example."""
    example = step.example_inputs(2, torch.Generator().manual_seed(0))
    with torch.no_grad():
        return torch.export.export(step, example, dynamic_shapes=step.dynamic_shapes(), strict=False)


def write_program(program: torch.export.ExportedProgram, path: str | Path) -> Path:
    """Save ``program`` as ``.pt2`` (load with ``torch.export.load(path).module()``)."""
    buffer = io.BytesIO()  # serialised in memory: a full disk is then an OSError of ours, not an abort
    torch.export.save(program, buffer)
    return atomic.write_bytes(path, buffer.getvalue())


def write_onnx(step: PolicyStep, program: torch.export.ExportedProgram, path: str | Path) -> Path:
    """Convert ``program`` (of ``step``) to one ONNX file (weights inside, opset 18)."""
    path = Path(path)
    # the exporter warns once per torchvision op it cannot register; attclf uses none
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        onnx_program = torch.onnx.export(program, input_names=list(step.input_names),
                                         output_names=list(step.output_names), opset_version=ONNX_OPSET,
                                         dynamo=True, external_data=False, verbose=False)
    finally:
        registration.setLevel(level)
    if onnx_program is None:  # only the TorchScript-based exporter returns None
        raise RuntimeError("torch.onnx.export returned no ONNX program")
    _name_batch_axis(onnx_program, step)
    # The proto serialised in memory and written by Python: a full disk is one error, no
    # partial file (the exporter's own file writer is C++).
    return atomic.write_bytes(path, onnx_program.model_proto.SerializeToString())


def _name_batch_axis(onnx_program: torch.onnx.ONNXProgram, step: PolicyStep) -> None:
    """Call the batch axis of the graph's inputs and outputs ``B``, as export.json does (the
    exporter names it after torch.export's internal symbol)."""
    import onnx_ir as ir

    graph = onnx_program.model.graph
    for value in (*graph.inputs, *graph.outputs):
        if value.shape is not None and value.name in step.batch_axes:
            dims = list(value.shape)
            dims[step.batch_axes[value.name]] = ir.SymbolicDim("B")
            value.shape = ir.Shape(dims)
