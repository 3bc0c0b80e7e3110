"""Batched coordinates and voxel quantisation, as ``ME.utils.batched_coordinates`` / ``sparse_quantize``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from loopclosure.sparse.coordinates import unique_rows
from odometry.base.errors import ConfigError, DataError

QUANTIZATION_MODES = ("first", "mean")


def _as_tensor(array, name: str) -> torch.Tensor:
    if isinstance(array, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(array))
    if isinstance(array, torch.Tensor):
        return array
    raise DataError(f"{name} must be a numpy array or a torch tensor, got {type(array).__name__}")


def batched_coordinates(
    coordinates: Sequence[np.ndarray | torch.Tensor], dtype: torch.dtype = torch.int32, device=None
) -> torch.Tensor:
    """Stack clouds (Ni, D) into (sum Ni, 1+D) rows ``[i, floor(c)]``, as ME's ``batched_coordinates``."""
    if len(coordinates) == 0:
        raise DataError("batched_coordinates needs at least one coordinate array")
    tensors = [_as_tensor(c, f"coordinates[{i}]") for i, c in enumerate(coordinates)]
    dimension = tensors[0].shape[1] if tensors[0].ndim == 2 else -1
    rows = []
    for i, t in enumerate(tensors):
        if t.ndim != 2 or t.shape[1] != dimension:
            raise DataError(f"coordinates[{i}] must be (N, {dimension}), got {tuple(t.shape)}")
        if t.dtype.is_floating_point:
            t = torch.floor(t)
        t = t.to(device=device or t.device, dtype=dtype)
        rows.append(torch.cat([torch.full((t.shape[0], 1), i, dtype=dtype, device=t.device), t], 1))
    return torch.cat(rows)


def _discretize(coordinates, quantization_size) -> torch.Tensor:
    """floor(coordinates / q) computed as ME does (numpy for numpy input, torch for torch input), as int32."""
    sizes = np.broadcast_to(np.asarray(quantization_size, dtype=np.float64), (coordinates.shape[1],))
    if np.any(sizes <= 0) or not np.all(np.isfinite(sizes)):
        raise ConfigError(f"quantization_size must be positive, got {quantization_size!r}")
    if isinstance(coordinates, np.ndarray):
        if not np.all(np.isfinite(coordinates)):
            raise DataError("coordinates hold NaN or infinite values")
        return torch.from_numpy(np.floor(coordinates / sizes).astype(np.int32))
    if coordinates.dtype.is_floating_point and not bool(torch.isfinite(coordinates).all()):
        raise DataError("coordinates hold NaN or infinite values")
    q = torch.tensor(sizes, dtype=torch.float32, device=coordinates.device)
    return torch.floor(coordinates / q).to(torch.int32)


def sparse_quantize(
    coordinates,
    features=None,
    quantization_size: float | Sequence[float] = 1,
    mode: str = "first",
    return_index: bool = False,
    return_inverse: bool = False,
):
    """Voxelise points: ``floor(coordinates / quantization_size)`` per axis, one row per occupied voxel.

    Voxels come in the order of their first point (ME's CPU behaviour). ``mode="first"`` keeps the feature of
    that first point (ME's ``sparse_quantize``); ``mode="mean"`` averages the features of the voxel's points.
    Returns ``coordinates`` (M, D) int32, then ``features`` (M, C) if given, ``index`` (M,) (the first point
    of each voxel) if ``return_index``, ``inverse`` (N,) (each point's voxel) if ``return_inverse``; a tuple
    when more than one.
    """
    if mode not in QUANTIZATION_MODES:
        raise ConfigError(f"mode must be one of {QUANTIZATION_MODES}, got {mode!r}")
    if coordinates.ndim != 2:
        raise DataError(f"coordinates must be (N, D), got shape {tuple(coordinates.shape)}")
    discrete = _discretize(coordinates, quantization_size)
    n = discrete.shape[0]
    if features is not None:
        features = _as_tensor(features, "features")
        if features.shape[0] != n:
            raise DataError(f"features have {features.shape[0]} rows but coordinates have {n}")
    _, inverse = unique_rows(discrete)
    voxels = int(inverse.max()) + 1 if n else 0
    points = torch.arange(n, device=discrete.device)
    first = torch.full((voxels,), n, dtype=torch.int64, device=discrete.device)
    first.scatter_reduce_(0, inverse, points, "amin")
    index, by_first = torch.sort(first)  # voxels ordered by their first point
    rank = torch.empty_like(by_first)
    rank[by_first] = torch.arange(voxels, device=discrete.device)
    inverse = rank[inverse]
    outputs = [discrete[index]]
    if features is not None:
        outputs.append(features[index] if mode == "first" else _voxel_mean(features, inverse, voxels))
    if return_index:
        outputs.append(index)
    if return_inverse:
        outputs.append(inverse)
    return outputs[0] if len(outputs) == 1 else tuple(outputs)


def _voxel_mean(features: torch.Tensor, inverse: torch.Tensor, voxels: int) -> torch.Tensor:
    """Per-voxel mean of the point features, summed in point order within each voxel (deterministic)."""
    if not features.dtype.is_floating_point:
        raise DataError(f"mode='mean' needs floating-point features, got {features.dtype}")
    order = torch.sort(inverse, stable=True).indices
    lengths = torch.bincount(inverse, minlength=voxels)
    squeeze = features.ndim == 1
    values = features[order].reshape(len(order), -1)
    mean = torch.segment_reduce(values, "mean", lengths=lengths)
    return mean.reshape(voxels) if squeeze else mean.reshape(voxels, *features.shape[1:])
