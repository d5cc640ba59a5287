"""Shared fixtures of the training tests: a configuration small enough for a step in ~0.1 s."""

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import torch
from focused_stereo.data.io import write_kitti_disparity
from focused_stereo.training.config import TrainConfig, load_config
from focused_stereo.training.train import TrainResult, train
from PIL import Image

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


@contextmanager
def one_thread() -> Iterator[None]:
    """Tiny models gain nothing from threads, and on a shared 2-core machine OpenMP threads that
    wait for each other made these tests ~10x slower. One thread also fixes the summation order,
    which the bit-exact comparisons between runs rely on."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(autouse=True, scope="module")
def one_intra_op_thread() -> Iterator[None]:
    """Every test here runs on one thread (restored afterwards for other folders)."""
    with one_thread():
        yield


def make_tiny_config(*overrides: str) -> TrainConfig:
    return load_config("cpu-small", overrides=[*TINY, *overrides])


@pytest.fixture
def tiny_config() -> Callable[..., TrainConfig]:
    """``tiny_config("loss.gamma=0.0", ...)``: the cpu-small preset shrunk, plus overrides."""
    return make_tiny_config


def write_sparse_kitti(root, count: int, size=(64, 64)) -> None:
    """Random pairs in the KITTI 2015 layout; pair i keeps a larger share of valid pixels than
    pair i - 1 (10 % to 90 %)."""
    rng = np.random.default_rng(0)
    training = root / "training"
    for folder in ("image_2", "image_3", "disp_occ_0"):
        (training / folder).mkdir(parents=True)
    for i in range(count):
        name = f"{i:06d}_10.png"
        for folder in ("image_2", "image_3"):
            pixels = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
            Image.fromarray(pixels).save(training / folder / name)
        disparity = torch.from_numpy(rng.uniform(1.0, 8.0, size).astype(np.float32))
        valid = torch.from_numpy(rng.random(size) < 0.1 + 0.8 * i / count)
        write_kitti_disparity(training / "disp_occ_0" / name, disparity, valid)


@pytest.fixture
def sparse_kitti() -> Callable[..., None]:
    """``sparse_kitti(root, count)``: :func:`write_sparse_kitti`, sparse ground truth whose
    density differs from pair to pair."""
    return write_sparse_kitti


@pytest.fixture(scope="session")
def straight_run(tmp_path_factory) -> tuple[TrainConfig, TrainResult]:
    """An uninterrupted 4-step focused-L1 run crossing an epoch (3 batches each), a learning-rate
    milestone (step 2) and a weight-schedule change (step 3); checkpoints at steps 2 and 4."""
    cfg = make_tiny_config("data.length=6", "train.keep_checkpoints=5")
    with one_thread():  # session fixtures start before the module-scoped thread setting
        result = train(cfg, tmp_path_factory.mktemp("straight"), progress=False)
    return cfg, result
