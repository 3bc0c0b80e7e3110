"""Sparse convolution with ME's weight layout and sparsity rules: per output row, the sum over kernel offsets.

A narrow layer on CPU runs one compiled kernel over blocks of output rows shared between the engine's
workers (``kernels.convolve_rows``: per row, the sum over its neighbours). A wider one, and every layer on
CUDA, goes offset by offset (``gather_mm_scatter``): gather the offset's source rows, multiply by its kernel
slice (BLAS), add onto its target rows; on CPU in chunks shared between the workers. Measured on 25k LiDAR
voxels: output-row blocks for wide layers too cut each offset's product into ~20-row pieces that BLAS runs
badly (1.5x spconv's time at 32 -> 32 against 0.8x); one im2col GEMM is 3-4x slower (it multiplies the
missing neighbours too; ``eval.bench.sparse`` keeps timing it).

Determinism: every output row is summed by one thread in a fixed order (offsets ascending), and the kernel
gradient sums each offset's pairs in fixed row blocks (``deterministic``), so results are bit-identical run
to run and for any thread count.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from loopclosure.sparse import blas, kernels
from loopclosure.sparse.coordinates import KernelMap, as_tuple
from loopclosure.sparse.deterministic import linear, mm, outer_sum, row_sum, scale_shift
from loopclosure.sparse.parallel import block_rows, blocks, engine_threads, run_blocks
from loopclosure.sparse.tensor import SparseTensor
from odometry.base.errors import ConfigError, DataError

# Layers with at most this many multiply-adds per pair, or this many in all, run the compiled row kernel:
# BLAS needs wider products to beat it, and below this much work handing each offset's product to BLAS
# (~40 us a call) costs more than the product.
DIRECT_MACS_PER_PAIR = 16 * 16
DIRECT_MACS = 16_000_000
# Output widths the row kernel accumulates eight channels at a time for (``kernels.convolve_rows_in_eights``).
EIGHTS_CHANNELS = (8, 16)


def runs_direct(kernel_map: KernelMap, c_in: int, c_out: int) -> bool:
    return c_in * c_out <= DIRECT_MACS_PER_PAIR or kernel_map.pair_count * c_in * c_out <= DIRECT_MACS


def convolve(features: torch.Tensor, kernel: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """``out[o] = sum_k features[in(o, k)] @ kernel[k]`` over the pairs of ``kernel_map`` (outside autograd)."""
    c_in, c_out = kernel.shape[1], kernel.shape[2]
    if features.device.type != "cpu" or not runs_direct(kernel_map, c_in, c_out):
        return gather_mm_scatter(features, kernel, kernel_map)
    out = features.new_empty(kernel_map.n_out, c_out)
    if kernel_map.n_out == 0:
        return out
    f, w, o = features.detach().contiguous().numpy(), kernel.detach().contiguous().numpy(), out.numpy()
    table = kernel_map.neighbors
    rows = kernels.convolve_rows_in_eights if c_out in EIGHTS_CHANNELS else kernels.convolve_rows
    run_blocks(_row_blocks(kernel_map, c_in * c_out), lambda start, stop: rows(f, w, table, o, start, stop))
    return out


def kernel_gradient(features: torch.Tensor, grad_out: torch.Tensor, kernel_map: KernelMap, shape) -> torch.Tensor:
    """``dL/dW[k] = sum over the pairs (i, o) of offset k of outer(features[i], grad_out[o])``.

    Narrow layers on CPU: one partial sum per block of output rows (compiled), added in block order. Wider ones
    offset by offset: on CPU each offset's pairs gathered and summed by one single-threaded product, the offsets
    shared between the workers (so the sum of an offset never depends on their number); on CUDA in fixed row
    blocks (``outer_sum``).
    """
    volume, c_in, c_out = shape
    features, grad_out = features.contiguous(), grad_out.contiguous()
    if features.device.type == "cpu" and runs_direct(kernel_map, c_in, c_out):
        if kernel_map.n_out == 0:
            return features.new_zeros(shape)
        spans = _row_blocks(kernel_map, c_in * c_out)
        partial = features.new_empty(len(spans), volume, c_in, c_out)
        f, g, p, table = features.numpy(), grad_out.numpy(), partial.numpy(), kernel_map.neighbors
        size = spans[0][1]
        run_blocks(spans, lambda start, stop: kernels.kernel_gradient_rows(f, g, table, p[start // size], start, stop))
        return row_sum(partial.view(len(spans), -1)).view(shape)
    grad = features.new_zeros(shape)
    if features.device.type != "cpu":
        for k in range(volume):
            if k == kernel_map.identity:
                grad[k] = outer_sum(features, grad_out)
            elif kernel_map.in_maps[k].numel():
                rows_in = features.index_select(0, kernel_map.in_maps[k])
                grad[k] = outer_sum(rows_in, grad_out.index_select(0, kernel_map.out_maps[k]))
        return grad
    sources, targets, bounds = kernel_map.pair_arrays()
    f, g = features.detach().numpy(), grad_out.detach().numpy()

    def offsets(first: int, last: int) -> None:
        for k in range(first, last):
            start, stop = int(bounds[k]), int(bounds[k + 1])
            if k == kernel_map.identity:
                torch.mm(features.t(), grad_out, out=grad[k])
            elif start < stop:
                rows_in, rows_out, rows_in_np, rows_out_np = _scratch(stop - start, c_in, c_out, features.dtype, False)
                kernels.gather_rows(f, sources, start, stop, rows_in_np)
                kernels.gather_rows(g, targets, start, stop, rows_out_np)
                torch.mm(rows_in.t(), rows_out, out=grad[k])

    run_blocks(blocks(volume, 1), offsets)
    return grad


def _row_blocks(kernel_map: KernelMap, macs_per_pair: int) -> list[tuple[int, int]]:
    pairs_per_row = max(1, round(kernel_map.pair_count / kernel_map.n_out))
    return blocks(kernel_map.n_out, block_rows(kernel_map.n_out, pairs_per_row * macs_per_pair))


def gather_mm_scatter(source: torch.Tensor, kernel: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """The per-offset form: ``out[t] += source[s] @ W[k]`` over the pairs (s, t) of every offset k, the identity
    offset first, then the others in offset order.

    On CPU the output rows are cut into tasks of about equal work (``convolution_pieces``; set by the map,
    never by the thread count) that share no row, so the engine's workers run them at once, one parallel region
    per layer; a task is one compiled call that gathers, multiplies (torch's own BLAS, ``blas``) and scatters
    each of its pieces in turn. On CUDA, and where torch's BLAS cannot be called from compiled code, each piece
    or offset goes through ``torch.mm``.
    """
    identity = kernel_map.identity
    if source.device.type != "cpu":
        slices = kernel.unbind(0)  # one call instead of a select per offset
        # The identity offset covers every row, so starting from its product saves a zero fill and one pass.
        out = (
            mm(source, slices[identity])
            if identity is not None
            else source.new_zeros(kernel_map.n_out, kernel.shape[2])
        )
        for k, w in enumerate(slices):
            sources, targets = kernel_map.in_maps[k], kernel_map.out_maps[k]
            if k != identity and sources.numel():
                out.index_add_(0, targets, mm(source.index_select(0, sources), w))
        return out
    c_in, c_out = kernel.shape[1], kernel.shape[2]
    piece_rows = block_rows(kernel_map.n_out, c_in * c_out)
    pieces, task_starts = kernel_map.convolution_pieces(_task_count(kernel_map, piece_rows), piece_rows)
    sources, targets, _ = kernel_map.pair_arrays()
    features, weights = source.detach().contiguous(), kernel.detach().contiguous()  # the backward's is transposed
    out = (
        features.new_empty(kernel_map.n_out, c_out)
        if identity is not None
        else features.new_zeros(kernel_map.n_out, c_out)
    )
    f, w, o = features.numpy(), weights.numpy(), out.numpy()
    gemm = blas.GEMM.get(features.dtype)
    centre = -1 if identity is None else identity

    def run_tasks(first_task: int, last_task: int) -> None:
        gathered, values, gathered_rows, value_rows = _scratch(piece_rows, c_in, c_out, features.dtype)
        first, last = int(task_starts[first_task]), int(task_starts[last_task])
        if gemm is not None:
            scratch = (gathered_rows, value_rows) + _gemm_arguments(gathered_rows.dtype)
            kernels.convolve_pieces(gemm, f, w, sources, targets, pieces, first, last, centre, o, scratch)
            return
        for k, start, stop in pieces[first:last].tolist():
            if k == centre:
                torch.mm(features[start:stop], weights[k], out=out[start:stop])
                continue
            rows = stop - start
            kernels.gather_rows(f, sources, start, stop, gathered_rows[:rows])
            torch.mm(gathered[:rows], weights[k], out=values[:rows])
            kernels.scatter_add_rows(o, targets, start, stop, value_rows[:rows])

    run_blocks(blocks(len(task_starts) - 1, 1), run_tasks)
    return out


# A layer is cut into a multiple of this many tasks of about equal work, so that two workers share it evenly;
# more, smaller tasks cut every offset's product into pieces BLAS runs slower (full network, 23k points, 1 / 2
# threads, tasks of equal rows: 1 task 651 / 511 ms, 2 tasks 662 / 450, 4 tasks 682 / 468, 8 tasks 753 / 502).
TASK_MULTIPLE = 2


def _task_count(kernel_map: KernelMap, piece_rows: int) -> int:
    """Tasks of a layer: about one piece of ``piece_rows`` pairs per offset each, rounded up to a multiple of
    `TASK_MULTIPLE`; a function of the map's sizes only."""
    counts = np.diff(kernel_map.pair_arrays()[2])
    others = [int(c) for k, c in enumerate(counts) if k != kernel_map.identity]
    reach = sum(others) / max(1, kernel_map.n_out * len(others))  # the share of rows an offset reaches
    tasks = -(-kernel_map.n_out // max(1, int(piece_rows / max(reach, 1e-3))))
    return max(TASK_MULTIPLE, -(-tasks // TASK_MULTIPLE) * TASK_MULTIPLE)


_gemm_local = threading.local()


def _gemm_arguments(dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """This thread's by-reference argument buffers of ``blas.gemm_rows`` for ``dtype``."""
    cache = getattr(_gemm_local, "arguments", None)
    if cache is None:
        cache = _gemm_local.arguments = {}
    if dtype not in cache:
        cache[dtype] = (np.empty(7, dtype=np.int32), np.empty(2, dtype=dtype))
    return cache[dtype]


_thread_scratch = threading.local()
_SCRATCH_VIEWS = 64  # piece shapes whose views a thread keeps (one per layer shape of the network)


def _scratch(rows: int, c_in: int, c_out: int, dtype: torch.dtype, keep: bool = True):
    """This thread's buffers for a piece's gathered rows and their product, as torch and NumPy views, reused
    from piece to piece: a fresh pair of half-megabyte tensors per piece cost 12-17 % of a 32 -> 32 layer on
    20k KITTI voxels (allocation and first touch), and making the four views again for each piece another 7 %.
    ``keep``: remember the views for the next piece of this shape (not for one-off shapes)."""
    key = (rows, c_in, c_out, dtype, torch.is_inference_mode_enabled())  # views made in inference mode stay there
    views = getattr(_thread_scratch, "views", None)
    if views is not None and key in views:
        return views[key]
    buffers = getattr(_thread_scratch, "buffers", None)
    if buffers is None or buffers.dtype != dtype or buffers.numel() < rows * (c_in + c_out):
        with torch.inference_mode(False):  # an inference tensor could not be written outside inference mode
            buffers = _thread_scratch.buffers = torch.empty(rows * (c_in + c_out), dtype=dtype)
        views = None
    if views is None or len(views) >= _SCRATCH_VIEWS:
        views = _thread_scratch.views = {}
    gathered = buffers[: rows * c_in].view(rows, c_in)
    values = buffers[rows * c_in : rows * (c_in + c_out)].view(rows, c_out)
    result = gathered, values, gathered.numpy(), values.numpy()
    if keep:
        views[key] = result
    return result


class SparseConvolutionFunction(torch.autograd.Function):
    """Autograd of ``convolve`` with respect to the features and the (kv, in, out) kernel."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, kernel: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(features, kernel)
        ctx.kernel_map = kernel_map
        with engine_threads():
            return convolve(features, kernel, kernel_map)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        features, kernel = ctx.saved_tensors
        kernel_map: KernelMap = ctx.kernel_map
        grad_out = grad_out.contiguous()
        grad_features = grad_kernel = None
        with engine_threads():
            if ctx.needs_input_grad[0]:  # the transposed convolution of the output gradient
                grad_features = convolve(grad_out, kernel.transpose(1, 2), kernel_map.transposed())
            if ctx.needs_input_grad[1]:
                grad_kernel = kernel_gradient(features, grad_out, kernel_map, kernel.shape)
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
