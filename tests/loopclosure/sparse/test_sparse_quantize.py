"""batched_coordinates and sparse_quantize against a brute-force per-point reference."""

import math

import numpy as np
import pytest
import torch

from loopclosure import sparse as ME


def _brute_force(points: np.ndarray, features: np.ndarray, size):
    """Voxels in first-occurrence order, with first feature, mean feature, first index and each point's voxel."""
    sizes = np.broadcast_to(np.asarray(size, dtype=np.float64), (points.shape[1],))
    voxels: dict[tuple, list[int]] = {}
    inverse = []
    for i, p in enumerate(points):
        key = tuple(math.floor(float(v) / float(s)) for v, s in zip(p, sizes, strict=True))
        voxels.setdefault(key, []).append(i)
        inverse.append(list(voxels).index(key))
    coords = np.array(list(voxels), dtype=np.int64).reshape(-1, points.shape[1])
    first = np.array([ids[0] for ids in voxels.values()])
    mean = np.stack([features[ids].astype(np.float64).mean(0) for ids in voxels.values()])
    return coords, first, mean, np.array(inverse)


@pytest.mark.parametrize("size", [1.0, 0.5, [0.3, 0.5, 1.875]])
def test_sparse_quantize_matches_brute_force(size):
    rng = np.random.default_rng(3)
    points = rng.uniform(-3.0, 3.0, (400, 3)).astype(np.float32)
    points[200:260] = points[:60]  # exact duplicates as well
    features = rng.normal(size=(400, 2)).astype(np.float32)
    coords, first, mean, inverse = _brute_force(points, features, size)
    q_coords, q_feats, q_index, q_inverse = ME.sparse_quantize(
        points, features, quantization_size=size, return_index=True, return_inverse=True
    )
    assert q_coords.dtype == torch.int32
    assert np.array_equal(q_coords.numpy(), coords)
    assert np.array_equal(q_index.numpy(), first)
    assert np.array_equal(q_inverse.numpy(), inverse)
    assert np.array_equal(q_feats.numpy(), features[first])
    _, mean_feats = ME.sparse_quantize(points, features, quantization_size=size, mode="mean")
    assert np.allclose(mean_feats.numpy(), mean, atol=1e-6)
    assert (coords < 0).any()  # negatives floored, not truncated


def test_torch_input_and_coordinates_only():
    points = torch.tensor([[-0.05, 0.0, 0.0], [-0.15, 0.0, 0.0], [0.04, 0.09, 0.0], [-0.06, 0.01, 0.0]])
    coords = ME.sparse_quantize(points, quantization_size=0.1)
    assert coords.tolist() == [[-1, 0, 0], [-2, 0, 0], [0, 0, 0]]


def test_batched_coordinates_floors_and_prepends_the_batch_index():
    out = ME.batched_coordinates([np.array([[0.5, -0.5, 2.0]]), torch.tensor([[1, 2, 3], [-1, -2, -3]])])
    assert out.dtype == torch.int32
    assert out.tolist() == [[0, 0, -1, 2], [1, 1, 2, 3], [1, -1, -2, -3]]
