"""Feature-wise modules, concatenation and global pooling with MinkowskiEngine's names and behaviour.

Every reduction over rows (batch-norm statistics, pooling, parameter gradients) runs through fixed-order
sums (``deterministic``), so these modules give the same bits whatever the thread count.
"""

from __future__ import annotations

import torch
from torch import nn

from loopclosure.sparse.deterministic import linear, row_sum, scale_shift, segment_sums
from loopclosure.sparse.parallel import map_rows
from loopclosure.sparse.tensor import SparseTensor
from odometry.base.errors import ConfigError, DataError

POOLING_MODES = ("avg", "max", "sum", "gem")


class MinkowskiBatchNorm(nn.Module):
    """``BatchNorm1d`` over the (N, C) feature rows of all clouds of the batch; parameters live in ``.bn``.

    Training-mode statistics are computed with fixed-order sums instead of torch's multi-threaded kernel (same
    formula: biased variance to normalise, unbiased to update ``running_var``); evaluation runs ``self.bn``.
    """

    def __init__(
        self,
        num_features: int,
        eps: float = 1e-5,
        momentum: float | None = 0.1,
        affine: bool = True,
        track_running_stats: bool = True,
    ):
        super().__init__()
        self.bn = nn.BatchNorm1d(
            num_features, eps=eps, momentum=momentum, affine=affine, track_running_stats=track_running_stats
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        bn = self.bn
        if not (bn.training or bn.running_mean is None):
            return x.replace_feature(map_rows(bn, x.F))
        n = x.F.shape[0]
        if n < 2:
            raise DataError(f"batch norm in training mode needs more than one voxel, got {n}")
        mean = row_sum(x.F) / n
        centred = x.F - mean
        var = row_sum(centred * centred) / n
        normalised = centred * torch.rsqrt(var + bn.eps)
        if bn.track_running_stats and bn.running_mean is not None:
            self._update_running_stats(mean.detach().flatten(), var.detach().flatten() * n / (n - 1))
        return x.replace_feature(scale_shift(normalised, bn.weight, bn.bias))

    @torch.no_grad()
    def _update_running_stats(self, mean: torch.Tensor, unbiased_var: torch.Tensor) -> None:
        bn = self.bn
        bn.num_batches_tracked += 1
        momentum = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
        bn.running_mean.mul_(1 - momentum).add_(momentum * mean)
        bn.running_var.mul_(1 - momentum).add_(momentum * unbiased_var)


class MinkowskiLayerNorm(nn.Module):
    """LayerNorm of each voxel's features over its channels (``weight``/``bias`` per channel)."""

    def __init__(self, num_features: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(map_rows(self._normalise, x.F))

    def _normalise(self, features: torch.Tensor) -> torch.Tensor:
        shape = (features.shape[1],)
        if torch.is_grad_enabled() and (features.requires_grad or self.weight.requires_grad or self.bias.requires_grad):
            # torch's affine layer norm sums the parameters' gradients over rows in an order that depends on
            # its threads; here they are fixed-order row sums.
            return scale_shift(torch.nn.functional.layer_norm(features, shape, eps=self.eps), self.weight, self.bias)
        # Without gradients the affine part fused: half the time (6,524 x 512 at 2 threads: 3.9 against 5.7 ms).
        return torch.nn.functional.layer_norm(features, shape, self.weight, self.bias, self.eps)


class MinkowskiReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(torch.relu(x.F))


class MinkowskiGELU(nn.Module):
    """GELU in its exact erf form (``torch.nn.GELU()``'s default)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(map_rows(torch.nn.functional.gelu, x.F))


class MinkowskiLinear(nn.Module):
    """A linear layer on the features; parameters in ``.linear`` (an ``nn.Linear``) like ME's."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_features, out_features, bias=bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(linear(x.F, self.linear.weight.t(), self.linear.bias))


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate features along channels; all tensors must share the manager and the coordinate key."""
    if not tensors:
        raise DataError("cat needs at least one sparse tensor")
    first = tensors[0]
    for i, t in enumerate(tensors[1:], start=1):
        if t.coordinate_manager is not first.coordinate_manager or t.coordinate_key != first.coordinate_key:
            raise DataError(
                f"cat: tensor {i} lies on coordinate set {t.coordinate_key} but tensor 0 on {first.coordinate_key}"
                + ("" if t.coordinate_manager is first.coordinate_manager else " (another coordinate manager)")
            )
    return first.replace_feature(torch.cat([t.F for t in tensors], dim=1))


def global_pool(x: SparseTensor, mode: str = "avg", p: torch.Tensor | float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """Per batch element b = 0..batch_size-1, pool the features of its voxels into one row: (B, C).

    ``avg`` mean, ``sum``, ``max``, ``gem``: ``mean(clamp(x, eps) ** p) ** (1 / p)`` (generalised mean).
    Rows are summed in row order within each element. An element without voxels gives 0 (max: -inf).
    """
    if mode not in POOLING_MODES:
        raise ConfigError(f"pooling mode must be one of {POOLING_MODES}, got {mode!r}")
    batch = x.C[:, 0].long()
    lengths = torch.bincount(batch, minlength=x.batch_size)
    features = x.F
    if batch.numel() and bool((batch[1:] < batch[:-1]).any()):  # batched_coordinates rows are already in order
        features = features.index_select(0, torch.sort(batch, stable=True).indices)
    if mode == "gem":
        # 2 ** (p log2 x) rather than pow: a third of pow's time with a tensor exponent (within 4e-6 relative),
        # and its backward is elementwise products instead of a second pow; base 2 runs in 0.8x the time of
        # exp(p log x) (6.6 against 7.9 ms on 6,524 x 512 at 2 threads).
        features = map_rows(lambda rows: torch.exp2(rows.clamp(min=eps).log2() * p), features)
    if mode == "max":
        return torch.segment_reduce(features, "max", lengths=lengths)
    sums = segment_sums(features, lengths)
    if mode == "sum":
        return sums
    mean = sums / lengths.clamp(min=1).unsqueeze(1).to(sums.dtype)
    return mean if mode == "avg" else mean.pow(1.0 / p)


class _GlobalPooling(nn.Module):
    mode = "avg"

    def forward(self, x: SparseTensor) -> SparseTensor:
        pooled = global_pool(x, self.mode)
        key = x.coordinate_manager.origin(pooled.shape[0], x.tensor_stride)
        return SparseTensor(pooled, coordinate_manager=x.coordinate_manager, coordinate_key=key)


class MinkowskiGlobalAvgPooling(_GlobalPooling):
    """Mean over the voxels of each batch element; output rows ``[b, 0, ..., 0]``."""

    mode = "avg"


class MinkowskiGlobalMaxPooling(_GlobalPooling):
    mode = "max"


class MinkowskiGlobalSumPooling(_GlobalPooling):
    mode = "sum"


class GeMPooling(nn.Module):
    """Generalised-mean pooling per batch element with a learnable exponent ``p`` (1,) -> (B, C) tensor."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.full((1,), float(p)))
        self.eps = eps

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_pool(x, "gem", p=self.p, eps=self.eps)
