"""Reductions whose summation order does not depend on the thread count (or the device's scheduling).

BLAS keeps the sum order of ``a @ w`` fixed across thread counts while the reduced dimension (columns of
``a``) is moderate, because it parallelises over rows and columns of the result; but it splits long
reductions across threads. So does torch's ``sum`` over rows of a narrow matrix, and with it the gradients of
``mm`` and of a bias (sums over the N rows). The helpers here keep such long sums in fixed blocks:
``torch.segment_reduce`` reduces each segment serially, which the tests check for 1 vs 2 threads.
"""

from __future__ import annotations

import torch

# Input-channel blocks of a product stay at most this wide (the tests check 1 vs 2 threads up to it); wider
# products are summed block by block in a fixed order. MKL split 1024-wide reductions between 2 threads (the
# full-width block4 pwconv2, 142 rows x 1024 -> 256, differed in the last bit), 768 it kept whole.
MAX_REDUCTION = 768
# Row block of ``outer_sum``: BLAS keeps a block's reduction in one thread (the tests check 1 vs 2 threads;
# 512-row blocks of a 1-channel input were already split between threads, so longer blocks are not safe).
ROW_BLOCK = 256
# Results of ``outer_sum`` with at most this many entries are summed elementwise (a 1 x 8 kernel gradient in
# 256-row blocks was split between 2 threads).
NARROW_RESULT = 256


def mm(a: torch.Tensor, w: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``a @ w`` (written into ``out`` if given, outside autograd) with a thread-count independent sum order.

    A single row runs as two: MKL's matrix-vector kernel splits reductions from 256 channels on between threads
    (kernel offsets with one pair hit this).
    """
    if a.shape[0] == 1:
        result = mm(torch.cat([a, a]), w)[:1]
        return result if out is None else out.copy_(result)
    if a.shape[1] <= MAX_REDUCTION:
        return a @ w if out is None else torch.mm(a, w, out=out)
    result = a[:, :MAX_REDUCTION] @ w[:MAX_REDUCTION]
    for start in range(MAX_REDUCTION, a.shape[1], MAX_REDUCTION):
        result = result + a[:, start : start + MAX_REDUCTION] @ w[start : start + MAX_REDUCTION]
    return result if out is None else out.copy_(result)


def row_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the rows of a 2-D tensor, as (1, C), in a fixed order."""
    if x.shape[0] == 0:
        return x.new_zeros(1, x.shape[1])
    return torch.segment_reduce(x, "sum", lengths=torch.tensor([x.shape[0]], device=x.device))


def outer_sum(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a.T @ b`` summed over rows in fixed blocks of ``ROW_BLOCK`` rows, independent of the thread count.

    Products with a tiny or single-row result (the stem's 1 -> C kernel) are formed elementwise and summed
    serially, since BLAS splits even short reductions between threads for such shapes.
    """
    n = a.shape[0]
    if a.shape[1] * b.shape[1] <= NARROW_RESULT or min(a.shape[1], b.shape[1]) == 1:
        return row_sum((a[:, :, None] * b[:, None, :]).flatten(1)).view(a.shape[1], b.shape[1])
    if n <= ROW_BLOCK:
        return a.t() @ b
    blocks = n // ROW_BLOCK
    full = blocks * ROW_BLOCK
    partial = torch.bmm(
        a[:full].view(blocks, ROW_BLOCK, -1).transpose(1, 2), b[:full].view(blocks, ROW_BLOCK, -1)
    ).flatten(1)
    if full < n:
        partial = torch.cat([partial, (a[full:].t() @ b[full:]).view(1, -1)])
    return row_sum(partial).view(a.shape[1], b.shape[1])


class LinearFunction(torch.autograd.Function):
    """``x @ w (+ bias)`` whose backward sums over rows with ``outer_sum`` / ``row_sum``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        ctx.bias_shape = None if bias is None else bias.shape
        out = mm(x, w)
        return out + bias if bias is not None else out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, w = ctx.saved_tensors
        grad = grad.contiguous()
        grad_x = mm(grad, w.t()) if ctx.needs_input_grad[0] else None
        grad_w = outer_sum(x, grad) if ctx.needs_input_grad[1] else None
        grad_b = row_sum(grad).view(ctx.bias_shape) if ctx.bias_shape is not None and ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b


class ScaleShiftFunction(torch.autograd.Function):
    """``x * scale + shift`` per channel (scale, shift broadcast over rows) with fixed-order parameter gradients."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, scale: torch.Tensor | None, shift: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, scale)
        ctx.shapes = (None if scale is None else scale.shape, None if shift is None else shift.shape)
        out = x if scale is None else x * scale
        return out if shift is None else out + shift

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, scale = ctx.saved_tensors
        scale_shape, shift_shape = ctx.shapes
        grad = grad.contiguous()
        grad_x = grad_scale = grad_shift = None
        if ctx.needs_input_grad[0]:
            grad_x = grad if scale is None else grad * scale
        if scale_shape is not None and ctx.needs_input_grad[1]:
            grad_scale = row_sum(grad * x).view(scale_shape)
        if shift_shape is not None and ctx.needs_input_grad[2]:
            grad_shift = row_sum(grad).view(shift_shape)
        return grad_x, grad_scale, grad_shift


def linear(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    return LinearFunction.apply(x, w, bias)


def scale_shift(x: torch.Tensor, scale: torch.Tensor | None, shift: torch.Tensor | None) -> torch.Tensor:
    """``x * scale + shift`` on (N, C) rows; either may be None."""
    return ScaleShiftFunction.apply(x, scale, shift)
