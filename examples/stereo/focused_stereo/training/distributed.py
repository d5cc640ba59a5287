"""Multi-process training helpers: ``torchrun`` setup, rank-0 duties, sharding and reductions.

``torchrun --nproc_per_node=N ...`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed` reads them and joins the process
group (NCCL on CUDA, gloo on CPU), one process under torchrun included, so that
``--nproc_per_node=1`` runs the same DDP code as several. Without torchrun everything here
degrades to a single process, so the training loop has one code path.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import torch
import torch.distributed as dist

from focused_stereo.errors import DeviceError

__all__ = [
    "DistContext",
    "all_reduce_sum",
    "barrier",
    "init_distributed",
    "is_device_name",
    "resolve_device",
    "shutdown_distributed",
]


@dataclass(frozen=True)
class DistContext:
    """Where this process sits: ``rank`` of ``world_size``, on ``device``."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    distributed: bool = False  # a process group runs: collectives, DDP and barriers are used
    owns_group: bool = False  # this context joined the process group (and should leave it)

    @property
    def is_main(self) -> bool:
        """Rank 0 writes logs and checkpoints."""
        return self.rank == 0


_DEVICE_NAME = re.compile(r"auto|cpu|cuda(:[0-9]+)?")


def is_device_name(name: str) -> bool:
    """Whether ``name`` is ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, the devices of this project
    (config ``train.device`` and every ``--device``)."""
    return _DEVICE_NAME.fullmatch(name) is not None


def resolve_device(name: str, local_rank: int = 0, *, what: str = "device") -> torch.device:
    """``"auto"``: CUDA when available; ``"cuda"`` under torchrun: the process's local GPU.

    Raises:
        DeviceError: an unknown name, or a CUDA device this machine lacks; the message names
            ``what`` (e.g. ``"--device"``, ``"train.device"``) and the device.
    """
    if not is_device_name(name):
        raise DeviceError(f"{what}: unknown device '{name}'; use auto, cpu, cuda or cuda:N")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    # Checked here, not left to torch: loading onto a missing GPU fails in torch.load, whose
    # errors read as a damaged checkpoint.
    if not torch.cuda.is_available():
        raise DeviceError(f"{what} is '{name}' but no CUDA device is available")
    device = torch.device("cuda", local_rank) if name == "cuda" else torch.device(name)
    count = torch.cuda.device_count()
    if device.index >= count:
        raise DeviceError(f"{what} is '{name}' but {device} does not exist (this machine has "
                          f"{count} CUDA device{'s' if count != 1 else ''})")
    return device


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    return default if value is None else int(value)


def init_distributed(device: str, *, what: str = "device") -> DistContext:
    """Join the process group described by the torchrun environment (or run alone).

    Under torchrun the group is joined for any world size, one process included; a group that
    the caller already started is used as it is.

    Args:
        device: the configured device (``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``).
        what: where ``device`` comes from, for error messages (``"train.device"``...).

    Raises:
        DeviceError: an unknown device, a CUDA device this machine lacks, or ``cuda:N`` for
            several processes of one node.
    """
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    if _env_int("LOCAL_WORLD_SIZE", 1) > 1 and device.startswith("cuda:"):
        # Every process of the node would take that one GPU, and NCCL fail at its first
        # collective ("Duplicate GPU detected").
        raise DeviceError(
            f"{what} is '{device}', one GPU for all {_env_int('LOCAL_WORLD_SIZE', 1)} processes "
            "of this node; under torchrun use 'cuda' (or auto), which gives each process the GPU "
            "of its local rank, and choose the GPUs with CUDA_VISIBLE_DEVICES"
        )
    resolved = resolve_device(device, local_rank, what=what)
    launched = world_size > 1 or dist.is_torchelastic_launched()
    owns_group = launched and not dist.is_initialized()
    if owns_group:
        if resolved.type == "cuda":
            torch.cuda.set_device(resolved)
        dist.init_process_group(
            backend="nccl" if resolved.type == "cuda" else "gloo",
            rank=rank,
            world_size=world_size,
        )
    distributed = dist.is_initialized()
    if distributed:  # the group's own rank and size, also for a group the caller started
        rank, world_size = dist.get_rank(), dist.get_world_size()
    return DistContext(
        rank=rank,
        world_size=world_size,
        local_rank=local_rank,
        device=resolved,
        distributed=distributed,
        owns_group=owns_group,
    )


def shutdown_distributed(ctx: DistContext) -> None:
    """Leave the process group if :func:`init_distributed` joined it."""
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    """Wait for every rank (no-op alone)."""
    if ctx.distributed:
        dist.barrier()


def all_reduce_sum(tensor: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """The element-wise sum of ``tensor`` over ranks (a new tensor; the input is unchanged)."""
    total = tensor.detach().clone()
    if ctx.distributed:
        dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return total
