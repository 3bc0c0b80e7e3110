"""Conversion between sparse tensors and dense grids (B, C, *grid), for tests and debugging."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from loopclosure.sparse.coordinates import as_tuple
from loopclosure.sparse.tensor import SparseTensor
from odometry.base.errors import DataError


def to_dense(x: SparseTensor, shape: Sequence[int] | None = None, min_coordinate: torch.Tensor | None = None):
    """``(dense, min_coordinate, tensor_stride)``: site c lands at grid index ``(c - min_coordinate) / stride``.

    ``min_coordinate`` defaults to the smallest coordinate per axis, ``shape`` (B, C, *grid) to the tight box.
    Inactive cells are zero. Differentiable with respect to the features.
    """
    stride = torch.tensor(x.tensor_stride, device=x.device)
    spatial = x.C[:, 1:].long()
    if min_coordinate is None:
        min_coordinate = spatial.min(0).values if len(spatial) else torch.zeros_like(stride)
    min_coordinate = torch.as_tensor(min_coordinate, device=x.device).long()
    index = torch.div(spatial - min_coordinate, stride, rounding_mode="floor")
    if shape is None:
        grid = (index.max(0).values + 1).tolist() if len(index) else [0] * x.dimension
        shape = (x.batch_size, x.F.shape[1], *grid)
    if len(index) and (bool((index < 0).any()) or bool((index >= torch.tensor(shape[2:], device=x.device)).any())):
        raise DataError(f"sites fall outside the dense grid {tuple(shape[2:])} from min_coordinate {min_coordinate}")
    channels_last = x.F.new_zeros((shape[0], *shape[2:], shape[1]))
    channels_last = channels_last.index_put((x.C[:, 0].long(), *index.t()), x.F)
    return channels_last.movedim(-1, 1), min_coordinate, x.tensor_stride


def from_dense(
    dense: torch.Tensor,
    min_coordinate: Sequence[int] | torch.Tensor | None = None,
    tensor_stride: int | Sequence[int] = 1,
    mask: torch.Tensor | None = None,
) -> SparseTensor:
    """A sparse tensor of the sites of a dense (B, C, *grid) tensor where ``mask`` (B, *grid) holds (default:
    any channel nonzero); grid index i becomes coordinate ``min_coordinate + i * stride``."""
    dimension = dense.ndim - 2
    stride = torch.tensor(as_tuple(tensor_stride, dimension, "tensor_stride"), device=dense.device)
    if mask is None:
        mask = dense.ne(0).any(1)
    if tuple(mask.shape) != (dense.shape[0], *dense.shape[2:]):
        raise DataError(f"mask must be (B, *grid) = {(dense.shape[0], *dense.shape[2:])}, got {tuple(mask.shape)}")
    offset = torch.zeros(dimension, dtype=torch.long, device=dense.device)
    if min_coordinate is not None:
        offset = torch.as_tensor(min_coordinate, device=dense.device).long()
    sites = mask.nonzero()
    coordinates = torch.cat([sites[:, :1], sites[:, 1:] * stride + offset], 1).int()
    return SparseTensor(dense.movedim(1, -1)[mask], coordinates, tensor_stride=tuple(stride.tolist()))


def kernel_to_conv_weight(kernel: torch.Tensor, kernel_size: Sequence[int]) -> torch.Tensor:
    """ME kernel (kv, in, out) as a ``torch.nn.functional.conv3d`` weight (out, in, k0, k1, k2) (spec A.8.7).

    Axis 0 of the dense grid is coordinate column 1; kernel index k = i0 + K0*i1 + K0*K1*i2.
    """
    kernel = kernel.reshape(-1, *kernel.shape[-2:])
    dims = len(kernel_size)
    grid = kernel.view(*reversed(tuple(kernel_size)), *kernel.shape[-2:])  # [i2, i1, i0, in, out]
    return grid.permute(dims + 1, dims, *range(dims - 1, -1, -1))


def kernel_to_conv_transpose_weight(kernel: torch.Tensor, kernel_size: Sequence[int]) -> torch.Tensor:
    """ME kernel (kv, in, out) as a ``conv_transpose3d`` weight (in, out, k0, k1, k2) (spec A.8.7)."""
    return kernel_to_conv_weight(kernel, kernel_size).transpose(0, 1)
