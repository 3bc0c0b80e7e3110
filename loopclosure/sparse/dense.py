"""ME kernels in the layouts of the dense ``conv3d`` / ``conv_transpose3d`` weights (tests, references)."""

from __future__ import annotations

from collections.abc import Sequence

import torch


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
