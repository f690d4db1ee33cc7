import numpy as np
import onnxruntime as ort
import pytest
import torch

from attclf.export import policy_step
from attclf.export.writer import export_program, write_onnx
from attclf.policies import IMAGE_KINDS

from .test_step import tiny_net


def outputs(step, session, x):
    """The step's outputs (eager) and the ONNX graph's on inputs ``x``."""
    with torch.inference_mode():
        ref = step(*x)
    ref = ref if isinstance(ref, tuple) else (ref,)
    return [r.numpy() for r in ref], session.run(None, {n: t.numpy() for n, t in zip(step.input_names, x)})


@pytest.mark.parametrize("kind", IMAGE_KINDS)
def test_onnx_reproduces_the_step(kind, tmp_path):
    """The ONNX graph gives the step's outputs on inputs it was not traced with (so it is not a
    constant of the tracing example). The fourth kind, att-CLF (state), is exported end to end
    by ``attclf export`` in tests/commands/test_export.py."""
    step = policy_step(tiny_net(kind))
    with torch.inference_mode():  # constants cached by an eager call must not spoil the export
        step(*step.example_inputs(2))
    program = export_program(step)
    session = ort.InferenceSession(str(write_onnx(step, program, tmp_path / "p.onnx")),
                                   providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == list(step.input_names)
    assert [o.name for o in session.get_outputs()] == list(step.output_names)
    first = None
    for seed in (11, 12):
        ref, got = outputs(step, session, step.example_inputs(1, torch.Generator().manual_seed(seed)))
        assert np.isfinite(ref[0]).all()
        for r, g in zip(ref, got):
            assert r.shape == g.shape and np.abs(g - r).max() <= 1e-5
        first = ref[0] if first is None else first
    assert np.abs(first - ref[0]).max() > 1e-3  # the two inputs really ask for different controls
