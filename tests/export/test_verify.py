"""Tests for attclf.export.verify: the batched replay against the PyTorch policy's drive."""

import numpy as np
import pytest

from attclf.export import policy_step
from attclf.export.frames import drive
from attclf.export.verify import compare_batched, module_runner, policy_runner, replay_batched

from .test_step import tiny_net


@pytest.mark.parametrize("kind", ["att_clf_image", "att_clf_state"])
def test_frames_fed_in_batches_give_the_policy_controls(kind):
    """Each frame with its recorded memory, in batches that wrap around, gives the control the
    PyTorch policy gave it in the drive; for the policy's own batched forward and the step."""
    net = tiny_net(kind)
    frames = drive(net, 12, seed=3, episode_steps=5)
    assert frames.starts.sum() == 3
    if kind == "att_clf_image":
        assert frames.memory["h"].shape == (12, 8) and not frames.memory["h"][frames.starts].any()
        assert np.abs(frames.memory["c"][~frames.starts]).min() > 0  # a real memory, not zeros
    else:
        assert frames.memory == {}
    step = policy_step(net)
    for batch in (1, 5, 12, 16):
        for run in (policy_runner(step), module_runner(step, step)):
            check = compare_batched("run", run, frames, batch)
            assert check.batch == batch and check.max_abs_diff <= 1e-6 and check.steps_per_s > 0


def test_a_runner_that_mixes_up_the_batch_fails_the_check():
    net = tiny_net("att_clf_state")
    frames = drive(net, 12, seed=4, episode_steps=12)
    run = policy_runner(policy_step(net))

    def swapped(inputs, memory):
        u, m = run(inputs, memory)
        return u[::-1], m

    assert compare_batched("ok", run, frames, 4).max_abs_diff <= 1e-6
    assert compare_batched("swapped", swapped, frames, 4).max_abs_diff > 1e-3
    with pytest.raises(ValueError, match="batch"):
        replay_batched(run, frames, 0)
