"""Multi-staged back-propagation (spec C.4): the exact gradient of a large batch with the memory of a chunk.

1. Forward every chunk without autograd (train mode, so BatchNorm uses chunk statistics) and concatenate.
2. Compute the loss over the whole batch (all ranks' embeddings under DDP) on a detached leaf and back-
   propagate it to the embeddings only: the gradient dL/dE is cached.
3. Forward each chunk again with autograd, in the same order (same BatchNorm statistics, no dropout in
   these models), and back-propagate the cached rows of dL/dE. Gradients accumulate; one optimiser step.

A batch of one chunk skips stage 1: a single forward with autograd gives the same gradient for about two
thirds of the cost (BatchNorm running statistics are then updated once per step instead of twice).

The model may be anything taking a chunk object and returning (n, d) embeddings or a dict with ``"global"``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel

from loopclosure.training.distributed import current, gather_embeddings

LossFn = Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, float]]]


def embed(model: torch.nn.Module, chunk: Any) -> torch.Tensor:
    """Run the model on one chunk and return its (n, d) embeddings."""
    out = model(chunk)
    return out["global"] if isinstance(out, dict) else out


def _free_cache(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()


def multistaged_step(
    model: torch.nn.Module,
    chunks: Sequence[Any],
    loss_fn: LossFn,
    optimizer: torch.optim.Optimizer | None = None,
) -> tuple[float, dict[str, float]]:
    """One training step over ``chunks`` (this rank's share of the batch). Returns (loss, loss stats).

    ``loss_fn`` receives the global batch's embeddings (this rank's rows at its slice when distributed).
    With ``optimizer`` None the gradients are left in the parameters' ``.grad`` (accumulated onto what is
    there) and no step is taken.
    """
    model.train()
    if len(chunks) == 1:
        return _single_chunk_step(model, chunks[0], loss_fn, optimizer)
    with torch.no_grad():
        local = torch.cat([embed(model, chunk) for chunk in chunks], dim=0)
    _free_cache(local.device)

    local.requires_grad_(True)
    loss, stats = loss_fn(gather_embeddings(local))
    loss.backward()
    # DDP averages parameter gradients over ranks, but each rank only holds its own rows' share of the
    # global-batch gradient: scaling by the world size turns that average back into the sum.
    cached = local.grad.detach() * current().world_size
    del local
    _free_cache(cached.device)

    if optimizer is not None:
        optimizer.zero_grad(set_to_none=True)
    start = 0
    for i, chunk in enumerate(chunks):
        last = i == len(chunks) - 1
        sync = contextlib.nullcontext() if last or not isinstance(model, DistributedDataParallel) else model.no_sync()
        with sync:
            emb = embed(model, chunk)
            emb.backward(gradient=cached[start : start + len(emb)])
        start += len(emb)
    if start != len(cached):
        raise RuntimeError(f"stage 3 produced {start} embeddings, stage 1 produced {len(cached)}")
    if optimizer is not None:
        optimizer.step()
    return float(loss.detach()), stats


def _single_chunk_step(
    model: torch.nn.Module, chunk: Any, loss_fn: LossFn, optimizer: torch.optim.Optimizer | None
) -> tuple[float, dict[str, float]]:
    if optimizer is not None:
        optimizer.zero_grad(set_to_none=True)
    loss, stats = loss_fn(gather_embeddings(embed(model, chunk)))
    # The same world-size scaling as the staged path: DDP averages what is a sum over the ranks' rows.
    (loss * current().world_size).backward()
    if optimizer is not None:
        optimizer.step()
    return float(loss.detach()), stats
