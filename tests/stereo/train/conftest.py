"""Shared fixtures of the training tests: a configuration small enough for a step in ~0.1 s."""

from collections.abc import Callable, Sequence

import pytest
from focused_stereo.config import TrainConfig, load_config

TINY = (
    "data.size=[64, 64]",
    "data.length=16",
    "data.val_length=2",
    "data.max_disparity=8.0",
    "model.width=0.0625",
    "model.max_displacement=4",
    "loss.weight_schedule=[[0, [1, 0.5, 0.25, 0.1, 0.1, 0.1, 0.1]], [3, [1, 0, 0, 0, 0, 0, 0]]]",
    "optim.lr=1e-3",
    "optim.milestones=[2]",
    "train.batch_size=2",
    "train.iterations=4",
    "train.log_every=1",
    "train.val_every=0",
    "train.val_batch_size=2",
    "train.ckpt_every=2",
    "train.device=cpu",
    "train.workers=0",
)


@pytest.fixture
def tiny_config() -> Callable[..., TrainConfig]:
    """``tiny_config("loss.gamma=0.0", ...)``: the cpu-small preset shrunk, plus overrides."""

    def make(*overrides: str, base: Sequence[str] = TINY) -> TrainConfig:
        return load_config("cpu-small", overrides=[*base, *overrides])

    return make
