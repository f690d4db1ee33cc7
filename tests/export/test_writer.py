import numpy as np
import onnxruntime as ort
import pytest
import torch

from attclf.export import policy_step
from attclf.export.writer import export_program, write_onnx, write_program

from .test_step import tiny_net

# One policy per step graph: without QP (V-E2E), QP and LSTM (att-CLF image: E2E-CLF and E2E-CLF
# + u_ref build the same graph with fewer heads), QP without memory (att-CLF state). Each
# export takes seconds; tests/export/test_step.py checks the step of every kind.
GRAPH_KINDS = ("v_e2e", "att_clf_image", "att_clf_state")


def outputs(step, session, x):
    """The step's outputs (eager) and the ONNX graph's on inputs ``x``."""
    with torch.inference_mode():
        ref = step(*x)
    ref = ref if isinstance(ref, tuple) else (ref,)
    return [r.numpy() for r in ref], session.run(None, {n: t.numpy() for n, t in zip(step.input_names, x)})


@pytest.mark.parametrize("kind", GRAPH_KINDS)
def test_graphs_reproduce_the_step_at_any_batch(kind, tmp_path):
    """The ONNX graph (onnxruntime) and the .pt2 program give the step's outputs at B = 1, 8 and
    64, on inputs they were not traced with (so not a constant of the tracing example), and
    name the batch axis B."""
    step = policy_step(tiny_net(kind))
    with torch.inference_mode():  # constants cached by an eager call must not spoil the export
        step(*step.example_inputs(2))
    program = export_program(step)
    session = ort.InferenceSession(str(write_onnx(step, program, tmp_path / "p.onnx")),
                                   providers=["CPUExecutionProvider"])
    loaded = torch.export.load(write_program(program, tmp_path / "p.pt2")).module()
    assert [i.name for i in session.get_inputs()] == list(step.input_names)
    assert [o.name for o in session.get_outputs()] == list(step.output_names)
    for value in (*session.get_inputs(), *session.get_outputs()):
        assert value.shape[step.batch_axes[value.name]] == "B"
    for batch in (1, 8, 64):
        x = step.example_inputs(batch, torch.Generator().manual_seed(batch))
        ref, got = outputs(step, session, x)
        with torch.inference_mode():
            pt2 = loaded(*x)
        pt2 = pt2 if isinstance(pt2, tuple) else (pt2,)
        assert np.isfinite(ref[0]).all() and ref[0].shape == (batch, 2)
        for r, g, p in zip(ref, got, pt2):
            assert r.shape == g.shape == p.shape and np.abs(g - r).max() <= 1e-5 and np.abs(p.numpy() - r).max() <= 1e-5
        if batch > 1:  # the frames really ask for different controls
            assert np.abs(ref[0] - ref[0][:1]).max() > 1e-3
