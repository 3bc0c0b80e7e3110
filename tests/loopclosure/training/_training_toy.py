"""A tiny model with the interface of the sparse networks (a chunk in, (B, d) embeddings out) for the tests."""

import numpy as np
import torch

from loopclosure import sparse as ME


class ToyPointNet(torch.nn.Module):
    """Per-point MLP with BatchNorm over all points of the chunk, mean-pooled per cloud."""

    def __init__(self, dim: int = 6, unused: bool = True):
        super().__init__()
        self.lin1 = torch.nn.Linear(4, 16)
        self.bn = torch.nn.BatchNorm1d(16)
        self.lin2 = torch.nn.Linear(16, dim)
        if unused:  # like MinkUNeXt's modules that are built but never run
            self.spare = torch.nn.Linear(3, 3)

    def forward(self, chunk: ME.SparseTensor) -> dict:
        features = chunk.F.to(self.lin1.weight.dtype)
        x = torch.cat([chunk.C[:, 1:].to(features.dtype) * 0.1, features], dim=1)
        h = self.lin2(torch.relu(self.bn(self.lin1(x))))
        index = chunk.C[:, 0].long()
        size = int(index.max()) + 1
        sums = torch.zeros(size, h.shape[1], dtype=h.dtype).index_add_(0, index, h)
        counts = torch.bincount(index, minlength=size).clamp(min=1).unsqueeze(1)
        return {"global": sums / counts}


def random_clouds(n: int, seed: int, dtype=torch.float64) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    clouds = []
    for i in range(n):
        m = int(rng.integers(5, 30))
        coords = rng.integers(-20, 20, size=(m, 3)) + (i // 2) * 3  # pairs of clouds look alike
        clouds.append((coords.astype(np.int32), rng.normal(size=(m, 1))))
    return clouds


def make_chunk(clouds, dtype=torch.float64) -> ME.SparseTensor:
    coords = ME.batched_coordinates([c for c, _ in clouds])
    feats = torch.from_numpy(np.concatenate([f for _, f in clouds])).to(dtype)
    return ME.SparseTensor(feats, coords)


def pair_masks(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Elements 2i and 2i+1 are positives; elements of neighbouring pairs are neutral; the rest negatives."""
    pair = torch.arange(n) // 2
    gap = (pair[:, None] - pair[None, :]).abs()
    positives = (gap == 0) & ~torch.eye(n, dtype=torch.bool)
    return positives, gap > 1


class FakeFrame:
    def __init__(self, points, intensity):
        self.points, self.intensity = points, intensity


class FakeSession:
    """A drive around a loop through a fixed random world of points, seen from each position (30 m radius).

    Sessions differ by a shift along the loop and by sensor noise, so the same place looks alike in all."""

    WORLD = np.random.default_rng(0).uniform([-90, -90, -1.5], [90, 90, 4.0], size=(6000, 3))
    REFLECTANCE = np.random.default_rng(1).uniform(0, 255, size=6000)

    def __init__(self, session: int, frames: int = 24, sensor: str = "vlp16"):
        from odometry.base.sensors import get_sensor

        self.session, self.name, self.uri = session, f"fake-{session}", f"fake:{session}?frames={frames}"
        self.sensor = get_sensor(sensor)
        t = np.linspace(0, 2 * np.pi, frames, endpoint=False) + 0.03 * session
        self.positions = np.column_stack([60 * np.cos(t), 60 * np.sin(t), np.zeros(frames)])

    def __len__(self):
        return len(self.positions)

    def __getitem__(self, i):
        rng = np.random.default_rng([self.session, i])
        local = self.WORLD - self.positions[i]
        near = np.linalg.norm(local[:, :2], axis=1) < 30.0
        points = local[near] + rng.normal(0, 0.05, size=(int(near.sum()), 3))
        return FakeFrame(points, self.REFLECTANCE[near].astype(np.float32))
