"""torch.distributed helpers: process-group setup from torchrun's environment and the embedding all-gather.

Every rank embeds its own slice of the global batch; the loss is computed over the concatenation of all
slices (the global batch), identically on every rank. The gather keeps the autograd graph of the local slice
only, so each rank back-propagates the loss into its own elements, and DDP's gradient averaging is undone by
scaling the cached gradient by the world size (see `multistage.multistaged_step`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_from_env(device: str = "cpu") -> DistInfo:
    """Join the process group torchrun describes (RANK, WORLD_SIZE, LOCAL_RANK); a no-op for one process.

    gloo on CPU, nccl on CUDA devices.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistInfo()
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend, rank=rank, world_size=world_size)
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank)


def current() -> DistInfo:
    """The rank and world size of the running process group (one process when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return DistInfo()
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=dist.get_rank())


def wrap_model(model: torch.nn.Module, info: DistInfo) -> torch.nn.Module:
    """DDP-wrap a model when distributed.

    ``find_unused_parameters``: MinkUNeXt keeps modules it never runs (spec A.2) for weight compatibility.
    ``forward_sync_buffers=False``: each rank keeps the BatchNorm statistics of its own chunks, as a single
    process would for those chunks, instead of rank 0's being pushed at every forward.
    """
    if not info.enabled:
        return model
    device_ids = [info.local_rank] if next(model.parameters()).is_cuda else None
    return DistributedDataParallel(
        model, device_ids=device_ids, find_unused_parameters=True, forward_sync_buffers=False
    )


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, DistributedDataParallel) else model


def gather_embeddings(local: torch.Tensor) -> torch.Tensor:
    """Concatenate every rank's (n, d) embeddings in rank order; gradients flow into the local slice only.

    All ranks must pass the same n (the sampler trims batches to a multiple of world_size * chunk).
    """
    info = current()
    if not info.enabled:
        return local
    slices = [torch.empty_like(local) for _ in range(info.world_size)]
    dist.all_gather(slices, local.detach().contiguous())
    slices[info.rank] = local
    return torch.cat(slices, dim=0)


def local_rows(n_global: int, info: DistInfo) -> slice:
    """The rows of a global batch of n_global elements that this rank embeds (contiguous, equal sizes)."""
    per_rank = n_global // info.world_size
    return slice(info.rank * per_rank, (info.rank + 1) * per_rank)
