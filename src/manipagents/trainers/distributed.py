"""Data-parallel offline training with `torch.distributed` and `DistributedDataParallel`.

Launch the same command on every process with `torchrun` (one machine:
`torchrun --nproc-per-node=2 -m manipagents.cli train ...`; several machines: the same
command on each with `--nnodes=N --rdzv-backend=c10d --rdzv-endpoint=HOST:PORT`). Each
rank samples its own batches (its sampler's seed is derived from the run's seed and the
rank) and runs the loss through torch's `DistributedDataParallel` wrapper, which
averages the gradients across ranks with bucketed all-reduces overlapped with the
backward pass; every rank then applies the same optimiser steps, so the replicas stay
identical and the effective batch is `world_size x train.batch_size`. The backend is
gloo on CPU and NCCL on CUDA. Rank 0 alone validates, evaluates, logs and writes
checkpoints.
"""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

__all__ = ["DistributedContext", "init_distributed"]


@dataclass(frozen=True)
class DistributedContext:
    """This process's place in a (possibly single-process) data-parallel run.

    >>> context = DistributedContext()
    >>> context.is_main, context.enabled
    (True, False)
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def data_parallel(self, module: nn.Module) -> nn.Module:
        """`module` wrapped for data-parallel gradients (itself when no process group is initialised).

        The wrapper copies rank 0's parameters and buffers to every rank once, then
        averages every parameter's gradient across ranks during each backward pass
        through its output, `g = (1/W) sum_r g_r`. Buffers (target networks, counters)
        are not re-broadcast at every forward: each rank updates them from identical
        parameters. Every trainable parameter must receive a gradient at every step.
        """
        if not (dist.is_available() and dist.is_initialized()):
            return module
        wrapped = DistributedDataParallel(module, broadcast_buffers=False)
        with torch.no_grad():
            for buffer in module.buffers():
                dist.broadcast(buffer, src=0)
        return wrapped

    def all_gather_object(self, obj: Any) -> list[Any]:
        """`[obj of rank 0, obj of rank 1, ...]` on every rank."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def init_distributed(device: str | torch.device | None = None, *, timeout_s: float = 3600.0) -> tuple[DistributedContext, torch.device | None]:
    """Join the process group described by torchrun's environment variables.

    Without `WORLD_SIZE` (or with `WORLD_SIZE=1`) this is a single-process run and
    nothing is initialised. The group is created once per process and kept until it
    exits, so one script may train several runs. Returns the context and the device
    this rank trains on (`cuda:LOCAL_RANK` for a CUDA `device`, else `device` unchanged).
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistributedContext(), None if device is None else torch.device(device)
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() and (device is None or torch.device(device).type == "cuda")
    if use_cuda:
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(
            backend="nccl" if use_cuda else "gloo",
            rank=rank,
            world_size=world_size,
            timeout=timedelta(seconds=timeout_s),
        )
        atexit.register(_destroy_group)
    train_device = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank), train_device


def _destroy_group() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()
