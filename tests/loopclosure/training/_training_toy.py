"""A tiny model with the interface of the sparse networks (a chunk in, (B, d) embeddings out) for the tests."""

import numpy as np
import torch

from loopclosure.training.data import SparseChunk


class ToyPointNet(torch.nn.Module):
    """Per-point MLP with BatchNorm over all points of the chunk, mean-pooled per cloud."""

    def __init__(self, dim: int = 6, unused: bool = True):
        super().__init__()
        self.lin1 = torch.nn.Linear(4, 16)
        self.bn = torch.nn.BatchNorm1d(16)
        self.lin2 = torch.nn.Linear(16, dim)
        if unused:  # like MinkUNeXt's modules that are built but never run
            self.spare = torch.nn.Linear(3, 3)

    def forward(self, chunk: SparseChunk) -> dict:
        x = torch.cat([chunk.coordinates[:, 1:].to(chunk.features.dtype) * 0.1, chunk.features], dim=1)
        h = self.lin2(torch.relu(self.bn(self.lin1(x))))
        index = chunk.coordinates[:, 0].long()
        sums = torch.zeros(chunk.size, h.shape[1], dtype=h.dtype).index_add_(0, index, h)
        counts = torch.bincount(index, minlength=chunk.size).clamp(min=1).unsqueeze(1)
        return {"global": sums / counts}


def random_clouds(n: int, seed: int, dtype=torch.float64) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    clouds = []
    for i in range(n):
        m = int(rng.integers(5, 30))
        coords = rng.integers(-20, 20, size=(m, 3)) + (i // 2) * 3  # pairs of clouds look alike
        clouds.append((coords.astype(np.int32), rng.normal(size=(m, 1))))
    return clouds


def make_chunk(clouds, dtype=torch.float64) -> SparseChunk:
    coords = np.concatenate([np.column_stack([np.full(len(c), b), c]) for b, (c, _) in enumerate(clouds)])
    feats = np.concatenate([f for _, f in clouds])
    return SparseChunk(torch.from_numpy(coords.astype(np.int32)), torch.from_numpy(feats).to(dtype), len(clouds))


def pair_masks(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Elements 2i and 2i+1 are positives; elements of neighbouring pairs are neutral; the rest negatives."""
    pair = torch.arange(n) // 2
    gap = (pair[:, None] - pair[None, :]).abs()
    positives = (gap == 0) & ~torch.eye(n, dtype=torch.bool)
    return positives, gap > 1
