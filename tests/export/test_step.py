import pytest
import torch

from attclf.export import policy_step
from attclf.policies import (
    POLICY_KINDS,
    BackboneConfig,
    HeadConfig,
    PolicyConfig,
    PolicyInputs,
    build_policy,
)


def tiny_net(kind: str, seed: int = 0):
    torch.manual_seed(seed)
    return build_policy(PolicyConfig(kind=kind, backbone=BackboneConfig(
        height=16, width=32, channels=(4, 4, 4, 4, 4), lstm_hidden=8, pool=(1, 2)),
        heads=HeadConfig(hidden=(16,)))).eval()


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_step_is_the_policy(kind):
    """The step (tensor QP) gives the policy's own forward (its regular QP) frame by frame."""
    net = tiny_net(kind)
    step = policy_step(net)
    x = step.example_inputs(6, torch.Generator().manual_seed(1))
    with torch.inference_mode():
        out = step(*x)
        if kind == "att_clf_state":
            ref = net(PolicyInputs(sensors=x[0][:, None, 2:4], state=x[0][:, None]))
            assert torch.allclose(out, ref.u[:, 0], rtol=0, atol=1e-6)
            return
        image, sensors, h, c = x
        ref = net(PolicyInputs(sensors=sensors[:, None], image=image[:, None]), (h, c))
        assert torch.allclose(out[0], ref.u[:, 0], rtol=0, atol=1e-6)
        assert torch.equal(out[1], ref.hidden[0]) and torch.equal(out[2], ref.hidden[1])
        # zero memory is the policy's fresh start (hidden=None)
        zeros = torch.zeros_like(h)
        fresh = net(PolicyInputs(sensors=sensors[:, None], image=image[:, None]))
        assert torch.allclose(step(image, sensors, zeros, zeros)[0], fresh.u[:, 0], rtol=0, atol=1e-6)


def test_unsolvable_state_gives_nan_not_a_control():
    step = policy_step(tiny_net("att_clf_state"))
    (state,) = step.example_inputs(3, torch.Generator().manual_seed(2))
    state[1, 0], state[1, 4] = 2.0, 0.5  # 1 - d * kappa = 0: the curvilinear singularity
    with torch.inference_mode():
        u = step(state)
    assert u[1].isnan().all() and u[[0, 2]].isfinite().all()
