"""Products and reductions whose summation order does not depend on the thread count (or the device's scheduling).

On CPU every BLAS call runs single-threaded on a row block whose size depends only on the product's shape
(``parallel``), so no thread count or CPU dispatch can split a reduction differently; the blocks are shared
between the engine's workers. Long sums over rows (the gradients of a kernel and of a bias, batch-norm
statistics) add per-block partial sums in block order with ``segment_sums``, which adds the rows of each
segment one after the other. The tests check 1 vs 2 and more threads.
"""

from __future__ import annotations

import torch

from loopclosure.sparse.parallel import block_rows, blocks, run_blocks


def mm(a: torch.Tensor, w: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``a @ w`` (written into ``out`` if given, outside autograd) with a thread-count independent sum order."""
    if a.device.type != "cpu":
        return a @ w if out is None else torch.mm(a, w, out=out)
    if out is None:
        out = a.new_empty(a.shape[0], w.shape[1])
    a, w = a.contiguous(), w.contiguous()
    spans = blocks(a.shape[0], block_rows(a.shape[0], a.shape[1] * w.shape[1]))
    run_blocks(spans, lambda start, stop: torch.mm(a[start:stop], w, out=out[start:stop]))
    return out


def segment_sums(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """(S, C) sums of consecutive row segments of the (N, C) ``x`` (``lengths`` rows each, summing to N), every
    segment's rows added one after the other (an empty segment gives 0).

    On CPU ``index_add`` does that: it adds the rows in index order, each row's columns at once, with the
    same bits as ``torch.segment_reduce`` (which it replaces, at a twentieth of its time: 0.5 against 13.6 ms
    on 6,000 x 512). On other devices its atomic adds have no fixed order, so ``segment_reduce`` stays there.
    """
    if x.device.type != "cpu":
        return torch.segment_reduce(x, "sum", lengths=lengths, initial=0.0)
    segment = torch.repeat_interleave(torch.arange(len(lengths), device=x.device), lengths)
    return x.new_zeros(len(lengths), *x.shape[1:]).index_add(0, segment, x)


def row_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the rows of a 2-D tensor, as (1, C), in a fixed order."""
    return segment_sums(x, torch.tensor([x.shape[0]], device=x.device))


def outer_sum(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a.T @ b``: per row block one product, the blocks' results added in block order."""
    if a.device.type != "cpu":
        return a.t() @ b
    a, b = a.contiguous(), b.contiguous()
    spans = blocks(a.shape[0], block_rows(a.shape[0], a.shape[1] * b.shape[1]))
    partial = a.new_empty(len(spans), a.shape[1] * b.shape[1])

    def block_product(start: int, stop: int) -> None:
        out = partial[start // spans[0][1]].view(a.shape[1], b.shape[1])
        torch.mm(a[start:stop].t(), b[start:stop], out=out)

    run_blocks(spans, block_product)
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
