"""Random sparse patterns on small grids and their dense equivalents, shared by the sparse-engine tests."""

from __future__ import annotations

import torch

from loopclosure import sparse as ME

ORIGIN = -4  # grid index 0 sits at coordinate -4: negative coordinates everywhere, aligned to strides 2 and 4


def random_sites(grid: int, batch: int, density: float, stride: int = 1, seed: int = 0) -> torch.Tensor:
    """Unique rows [b, c0, c1, c2] with c = ORIGIN + stride * index, index in [0, grid)^3; every batch element
    gets at least one site."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, grid, grid, grid, generator=g) < density
    mask[:, 0, 0, 0] = True
    sites = mask.nonzero()
    sites = sites[torch.randperm(len(sites), generator=g)]  # row order must not matter
    coordinates = sites.clone()
    coordinates[:, 1:] = ORIGIN + stride * sites[:, 1:]
    return coordinates.int()


def dense_of(x: ME.SparseTensor, grid: int, batch: int) -> torch.Tensor:
    """(B, C, grid, grid, grid) at the tensor's stride, grid index 0 at ORIGIN (differentiable)."""
    shape = (batch, x.F.shape[1], grid, grid, grid)
    return ME.to_dense(x, shape=shape, min_coordinate=torch.full((3,), ORIGIN))[0]


def site_mask(x: ME.SparseTensor, grid: int, batch: int) -> torch.Tensor:
    ones = x.replace_feature(torch.ones(len(x.F), 1, dtype=x.F.dtype))
    return dense_of(ones, grid, batch)[:, :1] > 0


def padding(kernel: int) -> tuple[int, int]:
    """Low/high padding that reproduces ME's region: odd kernels centred, even ones from the site upwards."""
    low = kernel // 2 if kernel % 2 else 0
    return low, kernel - 1 - low


def dense_conv(dense: torch.Tensor, kernel: torch.Tensor, size: int, stride: int, dilation: int = 1) -> torch.Tensor:
    low, high = padding(size)
    padded = torch.nn.functional.pad(dense, (low * dilation, high * dilation) * 3)
    weight = ME.kernel_to_conv_weight(kernel, (size,) * 3)
    return torch.nn.functional.conv3d(padded, weight, stride=stride, dilation=dilation)


def dense_conv_transpose(dense: torch.Tensor, kernel: torch.Tensor, size: int, stride: int, grid: int) -> torch.Tensor:
    """ME transposed conv on a dense grid: out[j*s + i - low] += in[j] W[i], cropped to the fine grid."""
    weight = ME.kernel_to_conv_transpose_weight(kernel, (size,) * 3)
    out = torch.nn.functional.conv_transpose3d(dense, weight, stride=stride)
    low, _ = padding(size)
    need = grid + low - out.shape[-1]
    if need > 0:
        out = torch.nn.functional.pad(out, (0, need) * 3)
    return out[..., low : low + grid, low : low + grid, low : low + grid]
