"""attclf.training.data: the training sets checked against the policy they train."""

from __future__ import annotations

import pytest

from attclf.policies import PolicyConfig
from attclf.training.config import TrainConfig, TrainingError
from attclf.training.data import check_dataset
from attclf.training.synthetic import SyntheticConfig, synthetic_splits


@pytest.mark.parametrize("kind", ["att_clf_cbf_state", "att_clf_cbf_image"])
def test_barrier_policies_refuse_data_without_obstacle_slots(kind):
    train, _ = synthetic_splits(SyntheticConfig(episodes=2, episode_len=8, seq_len=4, window_stride=4))
    check_dataset(train, TrainConfig(policy=PolicyConfig(kind="att_clf_state")), "training")  # lane keeping: fine
    with pytest.raises(TrainingError, match="obstacle dataset"):
        check_dataset(train, TrainConfig(policy=PolicyConfig(kind=kind)), "training")
