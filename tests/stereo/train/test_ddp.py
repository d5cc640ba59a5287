"""Two gloo processes under torchrun train the same model as one process with their global batch.

What is compared: the weights after 3 steps of (a) ``torchrun --nproc_per_node=2`` with
``train.batch_size=2`` and (b) one process with ``train.batch_size=4``, on a small tree in the
KITTI 2015 layout whose sparse ground truth gives every sample, and so each process's half of a
batch, a different number of valid pixels. The data order makes the two processes' batches the
halves of the single process's batch, and the loss normalisation (``rank_weights``) makes DDP's
gradient average the gradient of the global-batch mean; with a per-process mean instead, the
sparser half would weigh as much as the denser one and the weights would differ. The results
agree up to floating-point summation order, not bit for bit.
"""

import json
import os
import signal
import socket
import subprocess
import sys

import pytest
import torch
from focused_stereo.errors import DeviceError
from focused_stereo.training.checkpoint import read_checkpoint
from focused_stereo.training.config import save_config
from focused_stereo.training.distributed import (
    all_reduce_sum,
    init_distributed,
    shutdown_distributed,
)
from focused_stereo.training.train import train

WORKER = """
import sys
from focused_stereo.cli import main
sys.exit(main(["train", "--config", sys.argv[1], "--run-dir", sys.argv[2], "--no-progress",
               "--threads", "1"]))
"""


def run_group(command: list[str], timeout: float) -> subprocess.CompletedProcess:
    """Run ``command`` in a session of its own, so that a timeout kills torchrun's workers too
    (left alone, a hung worker would outlive the test)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_two_gloo_processes_match_one_process_on_the_global_batch(tiny_config, sparse_kitti,
                                                                 tmp_path):
    sparse_kitti(tmp_path / "kitti", count=10)
    common = (
        "data.dataset=kitti2015",
        f"data.root={tmp_path / 'kitti'}",
        "data.train_split=training",
        "data.holdout=2",  # 8 training pairs: 2 global batches of 4 per epoch
        "train.iterations=3",
        "train.ckpt_every=0",
        "loss.gamma=0.5",
    )
    single = train(tiny_config(*common, "train.batch_size=4"), tmp_path / "single", progress=False)

    config_path = tmp_path / "ddp.yaml"
    save_config(tiny_config(*common, "train.batch_size=2"), config_path)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={free_port()}",
        str(script),
        str(config_path),
        str(tmp_path / "ddp"),
    ]
    process = run_group(command, timeout=180)
    assert process.returncode == 0, process.stderr[-3000:]
    assert process.stdout.count("trained 3 steps") == 1  # the main process alone reports
    assert process.stderr.count("DistributedDataParallel over 2 processes (gloo)") == 1

    ddp_state = read_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")
    single_state = read_checkpoint(single.checkpoint)
    assert ddp_state["step"] == single_state["step"] == 3
    assert ddp_state["data"]["world_size"] == 2
    for key, value in single_state["model"].items():
        torch.testing.assert_close(ddp_state["model"][key], value, rtol=1e-4, atol=1e-6, msg=key)
    # Validation is split across the two processes (one held-out pair each) and merged.
    for key, value in single_state["metrics"].items():
        assert abs(ddp_state["metrics"][key] - value) <= 1e-4 * max(1.0, abs(value)), key
    # Rank 0 alone logs: one record per step.
    log = (tmp_path / "ddp" / "log.jsonl").read_text().splitlines()
    assert [r["step"] for r in map(json.loads, log) if r["kind"] == "train"] == [1, 2, 3]


def test_two_processes_finish_when_the_last_step_validates_and_saves(tiny_config, tmp_path):
    # Rank 1 used to ask the file system whether last.pt existed while rank 0 was still writing
    # it, save a second time, and wait in a collective that rank 0 never joined.
    config_path = tmp_path / "ddp.yaml"
    save_config(tiny_config("train.iterations=2", "train.ckpt_every=2", "train.val_every=2"),
                config_path)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    command = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2",
               "--master_addr=127.0.0.1", f"--master_port={free_port()}", str(script),
               str(config_path), str(tmp_path / "ddp")]
    process = run_group(command, timeout=120)
    assert process.returncode == 0, process.stderr[-3000:]
    assert read_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")["step"] == 2


def test_one_numbered_gpu_for_every_process_of_a_node_is_refused(monkeypatch):
    # Each process would call set_device(cuda:1), and NCCL fail with "Duplicate GPU detected";
    # refused before any CUDA call, so this runs on a machine without a GPU.
    for name, value in {"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1",
                        "LOCAL_WORLD_SIZE": "2"}.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(DeviceError, match="train.device is 'cuda:1', one GPU for all 2 processes"):
        init_distributed("cuda:1", what="train.device")


def test_one_process_under_torchrun_joins_a_process_group(monkeypatch):
    """``torchrun --nproc_per_node=1`` runs the DDP code path, collectives included."""
    for name, value in {"RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0",
                        "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
                        "TORCHELASTIC_RUN_ID": "test"}.items():
        monkeypatch.setenv(name, value)
    ctx = init_distributed("cpu")
    try:
        assert ctx.distributed and ctx.owns_group and ctx.world_size == 1
        assert torch.distributed.get_backend() == "gloo"
        assert all_reduce_sum(torch.ones(2), ctx).tolist() == [1.0, 1.0]
    finally:
        shutdown_distributed(ctx)
    assert not torch.distributed.is_initialized()


def test_a_process_outside_torchrun_runs_alone(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "TORCHELASTIC_RUN_ID"):
        monkeypatch.delenv(name, raising=False)
    ctx = init_distributed("cpu")
    assert not ctx.distributed and not ctx.owns_group and not torch.distributed.is_initialized()


def test_a_group_the_caller_started_gives_its_own_rank_and_size(monkeypatch):
    # The environment says otherwise: the group that runs is what the collectives reach.
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "3")
    store = torch.distributed.HashStore()
    torch.distributed.init_process_group("gloo", store=store, rank=0, world_size=1)
    try:
        ctx = init_distributed("cpu")
        assert ctx.distributed and not ctx.owns_group
        assert (ctx.rank, ctx.world_size) == (0, 1)
        shutdown_distributed(ctx)  # not its group: left running
        assert torch.distributed.is_initialized()
    finally:
        torch.distributed.destroy_process_group()
