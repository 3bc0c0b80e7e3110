"""Sparse convolution: gather, GEMM, scatter per kernel offset, with ME's weight layout and sparsity rules.

Per kernel offset: gather the source rows of its pairs, multiply by the offset's kernel slice, add the
products onto the target rows (``add_rows``). The identity offset of a submanifold map starts the sum as a plain
matmul.
Measured alternatives on 25k LiDAR voxels: one im2col GEMM is 3-4x slower (it multiplies the missing
neighbours too; ``eval.bench.sparse`` keeps timing it), and batching several offsets' pairs into big buffers
with one CSR scatter was slower as well (it loses the cache locality of a single offset's products).

Determinism: within an offset every target row appears at most once, so the scatter has no colliding writes
(no atomics race on CUDA) and offsets are added in a fixed order; the products reduce over input channels only
(BLAS keeps that order for any thread count) and the kernel gradient's reduction over rows is summed in fixed
row blocks (see ``deterministic``). Results are bit-identical run to run and for any thread count.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from loopclosure.errors import ConfigError, DataError
from loopclosure.sparse.coordinates import KernelMap, as_tuple
from loopclosure.sparse.deterministic import linear, mm, outer_sum, scale_shift
from loopclosure.sparse.parallel import engine_threads
from loopclosure.sparse.tensor import SparseTensor


def add_rows(out: torch.Tensor, rows: torch.Tensor, values: torch.Tensor) -> None:
    """``out[rows] += values`` for unique ``rows``; the same sums, hence the same bits, on either path.

    On CPU with several threads ``index_add_`` (a ``scatter_add_``) enters an OpenMP region on every call, which
    on a loaded machine cost 10-70 ms of spinning per call of a few hundred rows (vs 0.05 ms for gather, add,
    ``index_copy_``); with one thread, or on other devices, ``index_add_`` is 2-3x faster than the gather.
    """
    if out.device.type == "cpu" and torch.get_num_threads() > 1:
        out.index_copy_(0, rows, out.index_select(0, rows).add_(values))
    else:
        out.index_add_(0, rows, values)


def gather_mm_scatter(source: torch.Tensor, kernel: torch.Tensor, kernel_map: KernelMap, reverse: bool = False):
    """``out[t] += source[s] @ W[k]`` over the pairs (s, t) of every offset k; ``reverse`` runs the transposed
    map with ``W[k].T`` (the feature gradient). The identity offset first, then the others in offset order."""
    weights = kernel.transpose(1, 2) if reverse else kernel
    sources, targets = (
        (kernel_map.out_maps, kernel_map.in_maps) if reverse else (kernel_map.in_maps, kernel_map.out_maps)
    )
    n_target = kernel_map.n_in if reverse else kernel_map.n_out
    identity = kernel_map.identity
    # The identity offset covers every row, so starting from its product saves a zero fill and one pass.
    slices = weights.unbind(0)  # one call instead of a select per offset
    out = mm(source, slices[identity]) if identity is not None else source.new_zeros(n_target, weights.shape[2])
    for k, w in enumerate(slices):
        if k != identity and sources[k].numel():
            add_rows(out, targets[k], mm(source.index_select(0, sources[k]), w))
    return out


class SparseConvolutionFunction(torch.autograd.Function):
    """Autograd of ``gather_mm_scatter`` with respect to the features and the (kv, in, out) kernel."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, kernel: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(features, kernel)
        ctx.kernel_map = kernel_map
        with engine_threads():
            return gather_mm_scatter(features, kernel, kernel_map)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        with engine_threads():
            return SparseConvolutionFunction._gradients(ctx, grad_out)

    @staticmethod
    def _gradients(ctx, grad_out: torch.Tensor):
        features, kernel = ctx.saved_tensors
        m: KernelMap = ctx.kernel_map
        grad_out = grad_out.contiguous()
        want_features, want_kernel = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if want_features and not want_kernel:
            return gather_mm_scatter(grad_out, kernel, m, reverse=True), None, None
        grad_features = None
        if want_features:
            grad_features = (
                mm(grad_out, kernel[m.identity].t()) if m.identity is not None else features.new_zeros(features.shape)
            )
        grad_kernel = torch.zeros_like(kernel)
        if m.identity is not None:
            grad_kernel[m.identity] = outer_sum(features, grad_out)
        for k in range(kernel.shape[0]):
            if k == m.identity or not m.in_maps[k].numel():
                continue
            rows_out = grad_out.index_select(0, m.out_maps[k])  # gathered once for both gradients
            if want_features:
                add_rows(grad_features, m.in_maps[k], mm(rows_out, kernel[k].t()))
            grad_kernel[k] = outer_sum(features.index_select(0, m.in_maps[k]), rows_out)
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

    def _strided_output(self, manager, key):
        """The output coordinate key of a strided call: floor-parents (regular) or the finer set (transposed)."""
        raise NotImplementedError

    def forward(self, x: SparseTensor) -> SparseTensor:
        _check_input(x, self.in_channels, self.dimension, type(self).__name__)
        manager = x.coordinate_manager
        if all(s == 1 for s in self.stride):
            out_key = x.coordinate_key
        else:
            out_key = self._strided_output(manager, x.coordinate_key)
        kernel_map = None
        if not self.use_mm:
            kernel_map = manager.kernel_map(
                x.coordinate_key, out_key, self.kernel_size, self.dilation, transpose=self.is_transpose
            )
        return self._convolve(x, kernel_map, out_key)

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

    def _strided_output(self, manager, key):
        return manager.stride(key, self.stride)


class MinkowskiConvolutionTranspose(_ConvolutionBase):
    """Transposed sparse convolution writing only onto the manager's existing set at ``tensor_stride / stride``.

    The kernel map is the transpose of the regular map from that finer set to the input set (ME with
    ``expand_coordinates=False``); with kernel 2 and stride 2 each fine site receives its parent's features
    times ``kernel[k]``, k its child offset index.
    """

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, dilation=1, bias=False, dimension=3):
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias, dimension, True)

    def _strided_output(self, manager, key):
        return manager.finer(key, self.stride)
