"""Control smoothness metrics (attclf.evaluation.smoothness) on known sequences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from attclf.evaluation.smoothness import control_smoothness

torch.set_num_threads(1)

# --------------------------------------------------------------------------- smoothness


def test_smoothness_known_sequences():
    u = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, -0.5], [0.0, -0.5]])
    m = control_smoothness(u, dt=0.1)
    assert m.mean_abs_du_omega == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert m.mean_abs_du_a == pytest.approx((1.0 + 0.0 + 1.0) / 3)
    assert m.steering_tv == pytest.approx(0.1 * 1.5)
    delta = np.array([0.0, 0.05, 0.0, -0.05, -0.1])
    assert control_smoothness(u, delta=delta).steering_tv == pytest.approx(0.2)
    const = control_smoothness(np.tile([2.0, 0.1], (10, 1)), dt=0.1)
    assert const.mean_abs_du_omega == 0 and const.mean_abs_du_a == 0
    assert control_smoothness(torch.zeros(1, 2), dt=0.1).mean_abs_du_omega == 0
    with pytest.raises(ValueError):
        control_smoothness(u)  # neither delta nor dt
    with pytest.raises(ValueError):
        control_smoothness(u, delta=np.zeros(7))


