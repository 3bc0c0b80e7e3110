"""Sparse convolution: gather, GEMM, scatter per kernel offset, with ME's weight layout and sparsity rules.

Determinism: per kernel offset an output row receives at most one term, so the per-offset ``index_add_`` has
no colliding writes (no atomics race on CUDA), and offsets are accumulated in a fixed order. The products are
per-offset ``mm`` calls whose reduction runs over the input channels only, and the one reduction over rows,
the kernel gradient ``X_k^T G_k``, is summed in fixed row blocks (see ``deterministic``), so nothing depends on
the thread count.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from loopclosure.errors import ConfigError, DataError
from loopclosure.sparse.coordinates import KernelMap, as_tuple
from loopclosure.sparse.deterministic import linear, mm, outer_sum, scale_shift
from loopclosure.sparse.tensor import SparseTensor


def gather_mm_scatter(
    source: torch.Tensor,
    kernel: torch.Tensor,
    source_maps: list[torch.Tensor],
    target_maps: list[torch.Tensor],
    n_target: int,
    identity: int | None,
) -> torch.Tensor:
    """``out[target_maps[k]] += source[source_maps[k]] @ kernel[k]`` for every offset k, in offset order."""
    out = source.new_zeros(n_target, kernel.shape[2])
    for k in range(kernel.shape[0]):
        if k == identity:
            out += mm(source, kernel[k])
        elif source_maps[k].numel():
            out.index_add_(0, target_maps[k], mm(source.index_select(0, source_maps[k]), kernel[k]))
    return out


class SparseConvolutionFunction(torch.autograd.Function):
    """Autograd of ``gather_mm_scatter`` with respect to the features and the (kv, in, out) kernel."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, kernel: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(features, kernel)
        ctx.kernel_map = kernel_map
        m = kernel_map
        return gather_mm_scatter(features, kernel, m.in_maps, m.out_maps, m.n_out, m.identity)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        features, kernel = ctx.saved_tensors
        m: KernelMap = ctx.kernel_map
        grad_out = grad_out.contiguous()
        want_features, want_kernel = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_features = features.new_zeros(features.shape) if want_features else None
        grad_kernel = torch.zeros_like(kernel) if want_kernel else None
        for k in range(kernel.shape[0]):
            if k == m.identity:
                rows_in, rows_out = features, grad_out
            elif m.in_maps[k].numel():
                rows_in, rows_out = None, grad_out.index_select(0, m.out_maps[k])  # gathered once for both grads
            else:
                continue
            if want_features:
                product = mm(rows_out, kernel[k].t())
                if k == m.identity:
                    grad_features += product
                else:
                    grad_features.index_add_(0, m.in_maps[k], product)
            if want_kernel:
                if rows_in is None:
                    rows_in = features.index_select(0, m.in_maps[k])
                grad_kernel[k] = outer_sum(rows_in, rows_out)
        return grad_features, grad_kernel, None


def _check_input(x: SparseTensor, in_channels: int, dimension: int, name: str) -> None:
    if not isinstance(x, SparseTensor):
        raise DataError(f"{name} expects a SparseTensor, got {type(x).__name__}")
    if x.F.shape[1] != in_channels:
        raise DataError(f"{name} expects {in_channels} input channels, got features with {x.F.shape[1]}")
    if x.dimension != dimension:
        raise DataError(f"{name} is {dimension}-D but the tensor has {x.dimension} spatial axes")


class _ConvolutionBase(nn.Module):
    def __init__(self, in_channels, out_channels, kernel_size, stride, dilation, bias, dimension, is_transpose):
        super().__init__()
        if in_channels < 1 or out_channels < 1:
            raise ConfigError(f"channel counts must be positive, got {in_channels} -> {out_channels}")
        self.in_channels, self.out_channels, self.dimension = in_channels, out_channels, dimension
        self.kernel_size = as_tuple(kernel_size, dimension, "kernel_size")
        self.stride = as_tuple(stride, dimension, "stride")
        self.dilation = as_tuple(dilation, dimension, "dilation")
        self.is_transpose = is_transpose
        volume = math.prod(self.kernel_size)
        # ME stores a 1x1 stride-1 kernel 2-D (in, out) and applies it as a plain matmul.
        self.use_mm = volume == 1 and all(s == 1 for s in self.stride)
        shape = (in_channels, out_channels) if self.use_mm else (volume, in_channels, out_channels)
        self.kernel = nn.Parameter(torch.empty(shape))
        self.bias = nn.Parameter(torch.empty(1, out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # ME's reset_parameters: uniform +-1/sqrt(n), n = in*kv (regular) or out*kv (transposed).
        volume = math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt((self.out_channels if self.is_transpose else self.in_channels) * volume)
        with torch.no_grad():
            self.kernel.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def _convolve(self, x: SparseTensor, kernel_map: KernelMap, out_key) -> SparseTensor:
        if self.use_mm:
            return SparseTensor(
                linear(x.F, self.kernel, self.bias), coordinate_manager=x.coordinate_manager, coordinate_key=out_key
            )
        features = SparseConvolutionFunction.apply(x.F, self.kernel, kernel_map)
        if self.bias is not None:
            features = scale_shift(features, None, self.bias)
        return SparseTensor(features, coordinate_manager=x.coordinate_manager, coordinate_key=out_key)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"dilation={self.dilation}, bias={self.bias is not None}"
        )


class MinkowskiConvolution(_ConvolutionBase):
    """Sparse convolution; stride 1 is submanifold (outputs on the input sites), stride s outputs floor-parents.

    ``out[u] = sum_k in[u + offset_k] @ kernel[k]`` over the offsets whose input site exists; offsets follow
    ``kernel_offsets`` scaled by the input tensor stride times the dilation.
    """

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, dilation=1, bias=False, dimension=3):
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias, dimension, False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        _check_input(x, self.in_channels, self.dimension, type(self).__name__)
        manager = x.coordinate_manager
        if all(s == 1 for s in self.stride):
            out_key = x.coordinate_key
        else:
            out_key = manager.stride(x.coordinate_key, self.stride)
        kernel_map = None
        if not self.use_mm:
            kernel_map = manager.kernel_map(x.coordinate_key, out_key, self.kernel_size, self.dilation)
        return self._convolve(x, kernel_map, out_key)


class MinkowskiConvolutionTranspose(_ConvolutionBase):
    """Transposed sparse convolution writing only onto the manager's existing set at ``tensor_stride / stride``.

    The kernel map is the transpose of the regular map from that finer set to the input set (ME with
    ``expand_coordinates=False``); with kernel 2 and stride 2 each fine site receives its parent's features
    times ``kernel[k]``, k its child offset index.
    """

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, dilation=1, bias=False, dimension=3):
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias, dimension, True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        _check_input(x, self.in_channels, self.dimension, type(self).__name__)
        manager = x.coordinate_manager
        if all(s == 1 for s in self.stride):
            out_key = x.coordinate_key
        else:
            out_key = manager.finer(x.coordinate_key, self.stride)
        kernel_map = None
        if not self.use_mm:
            kernel_map = manager.kernel_map(x.coordinate_key, out_key, self.kernel_size, self.dilation, transpose=True)
        return self._convolve(x, kernel_map, out_key)
