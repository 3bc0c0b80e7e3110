"""``SparseTensor``: features on integer coordinates held by a shared coordinate manager."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from loopclosure.sparse.coordinates import CoordinateKey, CoordinateManager, as_tuple
from odometry.base.errors import ConfigError, DataError


class SparseTensor:
    """Features (N, C) on coordinates (N, 1+D) rows ``[batch, c0, ...]`` at a tensor stride, like ``ME.SparseTensor``.

    Give ``coordinates`` (registered in ``coordinate_manager``, a new one if None) or the ``coordinate_key`` of a
    set the manager already holds (what layers do for their outputs). Coordinates must be unique: merge points
    into voxels with ``sparse_quantize`` first.
    """

    def __init__(
        self,
        features: torch.Tensor,
        coordinates: torch.Tensor | None = None,
        tensor_stride: int | Sequence[int] = 1,
        coordinate_manager: CoordinateManager | None = None,
        coordinate_key: CoordinateKey | None = None,
    ):
        if not isinstance(features, torch.Tensor) or features.ndim != 2:
            raise DataError(f"features must be a 2-D tensor (N, C), got {getattr(features, 'shape', type(features))}")
        if coordinate_key is not None:
            if coordinate_manager is None:
                raise ConfigError("a coordinate_key needs the coordinate_manager that holds it")
            coordinates = coordinate_manager.coordinates(coordinate_key)
        elif coordinates is None:
            raise ConfigError("SparseTensor needs coordinates or a coordinate_key")
        else:
            if not isinstance(coordinates, torch.Tensor) or coordinates.ndim != 2:
                raise DataError(f"coordinates must be a 2-D tensor (N, 1+D), got {getattr(coordinates, 'shape', None)}")
            dimension = coordinates.shape[1] - 1
            if coordinate_manager is None:
                coordinate_manager = CoordinateManager(dimension=dimension)
            elif coordinate_manager.dimension != dimension:
                raise DataError(
                    f"coordinates have {dimension} spatial axes, the manager {coordinate_manager.dimension}"
                )
            coordinate_key = coordinate_manager.insert(coordinates, as_tuple(tensor_stride, dimension, "tensor_stride"))
        if features.shape[0] != coordinates.shape[0]:
            raise DataError(f"features have {features.shape[0]} rows but coordinates have {coordinates.shape[0]}")
        if features.device != coordinates.device:
            raise DataError(f"features are on {features.device} but coordinates on {coordinates.device}")
        self._F = features
        self._C = coordinates
        self.coordinate_manager = coordinate_manager
        self.coordinate_key = coordinate_key

    @property
    def F(self) -> torch.Tensor:
        return self._F

    features = F

    @property
    def C(self) -> torch.Tensor:
        return self._C

    coordinates = C

    @property
    def tensor_stride(self) -> tuple[int, ...]:
        return self.coordinate_key.tensor_stride

    @property
    def dimension(self) -> int:
        return self._C.shape[1] - 1

    @property
    def device(self) -> torch.device:
        return self._F.device

    @property
    def dtype(self) -> torch.dtype:
        return self._F.dtype

    @property
    def shape(self) -> torch.Size:
        return self._F.shape

    @property
    def batch_size(self) -> int:
        """Largest batch index + 1 (0 when empty)."""
        return int(self._C[:, 0].max()) + 1 if self._C.shape[0] else 0

    def replace_feature(self, features: torch.Tensor) -> SparseTensor:
        """The same coordinates (same key and manager) with new features."""
        return SparseTensor(features, coordinate_manager=self.coordinate_manager, coordinate_key=self.coordinate_key)

    def _batch_rows(self) -> list[torch.Tensor]:
        batch = self._C[:, 0].long()
        return [(batch == b).nonzero().flatten() for b in range(self.batch_size)]

    @property
    def decomposed_features(self) -> list[torch.Tensor]:
        """Features of each batch element 0..batch_size-1, in row order."""
        return [self._F[rows] for rows in self._batch_rows()]

    @property
    def decomposed_coordinates(self) -> list[torch.Tensor]:
        """Spatial coordinates (Ni, D) of each batch element."""
        return [self._C[rows, 1:] for rows in self._batch_rows()]

    def dense(self, shape: torch.Size | None = None, min_coordinate: torch.Tensor | None = None):
        """``(dense (B, C, *grid), min_coordinate, tensor_stride)`` as ME's ``SparseTensor.dense``."""
        return to_dense(self, shape=shape, min_coordinate=min_coordinate)

    @classmethod
    def from_dense(cls, dense: torch.Tensor, min_coordinate=None, tensor_stride: int | Sequence[int] = 1, mask=None):
        """The nonzero sites (or the ``mask`` sites) of a dense (B, C, *grid) tensor."""
        return from_dense(dense, min_coordinate=min_coordinate, tensor_stride=tensor_stride, mask=mask)

    def _same_sites(self, other: SparseTensor, op: str) -> None:
        if other.coordinate_manager is not self.coordinate_manager or other.coordinate_key != self.coordinate_key:
            raise DataError(
                f"cannot {op} sparse tensors on different coordinate sets ({self.coordinate_key} vs "
                f"{other.coordinate_key}, same manager: {other.coordinate_manager is self.coordinate_manager})"
            )

    def _binary(self, other, op, name: str) -> SparseTensor:
        if isinstance(other, SparseTensor):
            self._same_sites(other, name)
            other = other.F
        return self.replace_feature(op(self._F, other))

    def __add__(self, other):
        return self._binary(other, torch.add, "add")

    __radd__ = __add__

    def __sub__(self, other):
        return self._binary(other, torch.sub, "subtract")

    def __mul__(self, other):
        return self._binary(other, torch.mul, "multiply")

    __rmul__ = __mul__

    def __neg__(self) -> SparseTensor:
        return self.replace_feature(-self._F)

    def __repr__(self) -> str:
        return (
            f"SparseTensor(N={self._F.shape[0]}, C={self._F.shape[1]}, tensor_stride={self.tensor_stride}, "
            f"key={self.coordinate_key}, device={self.device})"
        )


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
