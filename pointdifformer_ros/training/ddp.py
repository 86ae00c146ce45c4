"""torch.distributed glue: the same training command runs alone or under ``torchrun``.

``torchrun`` sets RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR / MASTER_PORT; with WORLD_SIZE > 1
the process group is initialised with nccl on CUDA and gloo on CPU.
"""
from __future__ import annotations

import datetime
import inspect
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from pointdifformer_ros.errors import UserError

# Rank 0 may spend a long time building the data cache while the others wait in a barrier.
PROCESS_GROUP_TIMEOUT = datetime.timedelta(hours=6)


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise UserError(f"environment variable {name}={value!r} is not an integer") from None


def init_distributed(device: torch.device) -> DistInfo:
    """Join the process group described by the torchrun environment (a no-op when alone)."""
    info = DistInfo(_env_int("RANK", 0), _env_int("WORLD_SIZE", 1), _env_int("LOCAL_RANK", 0))
    if info.enabled and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend=backend, timeout=PROCESS_GROUP_TIMEOUT)
    return info


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def all_gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """Every rank's ``obj`` in rank order (just ``[obj]`` when alone)."""
    if not info.enabled:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, info: DistInfo) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if not info.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def mean_over_ranks(values: torch.Tensor, info: DistInfo, device: torch.device) -> torch.Tensor:
    """Element-wise mean of a small CPU tensor over all ranks (itself when alone)."""
    if not info.enabled:
        return values
    buf = values.to(device)
    dist.all_reduce(buf, op=dist.ReduceOp.SUM)
    return buf.cpu() / info.world_size


def no_forward_buffer_sync() -> dict[str, bool]:
    """DDP keyword that stops rank 0's buffers overwriting the others' at every forward
    (``forward_sync_buffers`` in newer torch, ``broadcast_buffers`` before)."""
    params = inspect.signature(torch.nn.parallel.DistributedDataParallel.__init__).parameters
    return {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {"broadcast_buffers": False}


def average_buffers(module: torch.nn.Module, info: DistInfo) -> None:
    """Average floating-point buffers (BatchNorm running statistics) over ranks, in place.

    Training runs DDP with ``broadcast_buffers=False``: every rank updates its running statistics
    from its own batches, and since those updates are linear (exponential moving averages),
    averaging at the sync points equals averaging after every step — all ranks' data count,
    not just rank 0's. Called before validation and checkpoints, so replicas are identical there.
    """
    if not info.enabled:
        return
    for buf in module.buffers():
        if buf.is_floating_point():
            dist.all_reduce(buf, op=dist.ReduceOp.SUM)
            buf.div_(info.world_size)
        else:
            dist.broadcast(buf, src=0)


def shutdown(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()
