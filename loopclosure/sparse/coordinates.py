"""The coordinate manager: every coordinate set of a batch by key, and the kernel maps between them.

The manager caches each set's sorted index and each kernel map it builds, so the layers of a network share
them; strided sets are the floor-parents of a finer one, transposed maps the transposes of regular ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from loopclosure.sparse.kernel_map import (
    KernelMap,
    build_kernel_map,
    build_neighbor_map,
    kernel_offsets,
    kernel_reach,
)
from loopclosure.sparse.keys import (
    DEFAULT_PAD,
    CoordinateKey,
    Linearizer,
    SortedIndex,
    as_tuple,
    strided_coordinates,
    unique_rows,
    validate_coordinates,
)
from odometry.base.errors import ConfigError, DataError

__all__ = [
    "CoordinateKey",
    "CoordinateManager",
    "KernelMap",
    "as_tuple",
    "kernel_offsets",
    "unique_rows",
]


@dataclass
class CoordinateManager:
    """Holds the coordinate sets of one batch at every tensor stride and caches the kernel maps between them."""

    dimension: int = 3
    _sets: dict[CoordinateKey, torch.Tensor] = field(default_factory=dict, repr=False)
    _strided: dict[tuple[CoordinateKey, tuple[int, ...]], CoordinateKey] = field(default_factory=dict, repr=False)
    _kernel_maps: dict[tuple, KernelMap] = field(default_factory=dict, repr=False)
    _indices: dict[CoordinateKey, SortedIndex] = field(default_factory=dict, repr=False)
    _set_bounds: dict[CoordinateKey, tuple | None] = field(default_factory=dict, repr=False)

    def insert(self, coordinates: torch.Tensor, tensor_stride: tuple[int, ...]) -> CoordinateKey:
        """Register a validated, duplicate-free coordinate set; the first set of a stride gets the tag ``""``."""
        for key, existing in self._sets.items():
            if key.tensor_stride == tensor_stride and existing is coordinates:
                return key
        validate_coordinates(coordinates, tensor_stride)
        index = SortedIndex.build(coordinates, _pad(tensor_stride))
        if bool((index.keys[1:] == index.keys[:-1]).any()):
            raise DataError("coordinates hold duplicate rows; merge them with sparse_quantize first")
        return self._register(coordinates, tensor_stride, index)

    def _register(self, coordinates: torch.Tensor, tensor_stride: tuple[int, ...], index: SortedIndex) -> CoordinateKey:
        tag, count = "", len(self._sets)
        while CoordinateKey(tensor_stride, tag) in self._sets:
            tag, count = str(count), count + 1
        key = CoordinateKey(tensor_stride, tag)
        self._sets[key] = coordinates
        self._indices[key] = index
        return key

    def coordinates(self, key: CoordinateKey) -> torch.Tensor:
        if key not in self._sets:
            raise ConfigError(f"coordinate key {key} is not in this coordinate manager")
        return self._sets[key]

    def keys(self) -> list[CoordinateKey]:
        return list(self._sets)

    def stride(self, key: CoordinateKey, stride: tuple[int, ...]) -> CoordinateKey:
        """The key of the floor-parent set of ``key`` at ``tensor_stride * stride`` (built once)."""
        if all(s == 1 for s in stride):
            return key
        cached = self._strided.get((key, stride))
        if cached is not None:
            return cached
        out_stride = tuple(s * t for s, t in zip(key.tensor_stride, stride, strict=True))
        parents, index = strided_coordinates(self.coordinates(key), out_stride, _pad(out_stride))
        canonical = CoordinateKey(out_stride)
        existing = self._sets.get(canonical)
        if existing is not None and existing.shape == parents.shape and torch.equal(existing, parents):
            out_key = canonical
        else:
            out_key = self._register(parents, out_stride, index)
        self._strided[(key, stride)] = out_key
        return out_key

    def finer(self, key: CoordinateKey, stride: tuple[int, ...]) -> CoordinateKey:
        """The existing canonical set at ``tensor_stride / stride``, which a transposed convolution writes onto."""
        if any(s % t for s, t in zip(key.tensor_stride, stride, strict=True)):
            raise ConfigError(f"transposed stride {stride} does not divide the tensor stride {key.tensor_stride}")
        fine = CoordinateKey(tuple(s // t for s, t in zip(key.tensor_stride, stride, strict=True)))
        if fine not in self._sets:
            raise ConfigError(
                f"no coordinate set at tensor stride {fine.tensor_stride} to write the transposed convolution onto"
            )
        return fine

    def origin(self, batch_size: int, tensor_stride: tuple[int, ...]) -> CoordinateKey:
        """The set of rows ``[b, 0, ..., 0]`` for b < batch_size (outputs of global pooling), built once."""
        key = CoordinateKey(tensor_stride, f"origin{batch_size}")
        if key not in self._sets:
            rows = torch.zeros(batch_size, self.dimension + 1, dtype=torch.int32, device=self._device())
            rows[:, 0] = torch.arange(batch_size)
            self._sets[key] = rows
        return key

    def _bounds(self, key: CoordinateKey) -> tuple[tuple[int, ...], tuple[int, ...]] | None:
        """Per-column (min, max) of a set's rows, computed once (None for an empty set)."""
        if key not in self._set_bounds:
            rows = self.coordinates(key).to(torch.int64)
            bounds = (tuple(rows.min(0).values.tolist()), tuple(rows.max(0).values.tolist())) if rows.shape[0] else None
            self._set_bounds[key] = bounds
        return self._set_bounds[key]

    def _index(self, key: CoordinateKey, reach: tuple[int, ...], out_key: CoordinateKey | None) -> SortedIndex:
        """The set's sorted index, rebuilt with a wider box if rows moved by ``reach`` could leave it."""
        index = self._indices.get(key)
        coordinates = self.coordinates(key)
        if index is None or not index.contains_box(self._bounds(key), reach):
            pad = tuple(max(r, p) for r, p in zip(reach, index.pad if index else reach, strict=True))
            index = self._indices[key] = SortedIndex.build(coordinates, pad)
        if out_key is not None and not index.contains_box(self._bounds(out_key), reach):
            out_coordinates = self.coordinates(out_key)
            # an unrelated output set: a one-off box covering both
            linearizer = Linearizer.covering([coordinates, out_coordinates], pad=torch.tensor(reach))
            keys, order = torch.sort(linearizer.keys(coordinates))
            return SortedIndex(linearizer, keys, order, reach)
        return index

    def _device(self) -> torch.device:
        return next(iter(self._sets.values())).device if self._sets else torch.device("cpu")

    def kernel_map(
        self,
        in_key: CoordinateKey,
        out_key: CoordinateKey,
        kernel_size: tuple[int, ...],
        dilation: tuple[int, ...],
        transpose: bool = False,
    ) -> KernelMap:
        """The cached kernel map of a convolution from ``in_key`` to ``out_key``.

        Regular: the region around each output site, offsets scaled by the input stride. Transposed: the
        transpose of the regular map from the finer output set onto the coarser input set (ME's definition).
        """
        cache_key = (in_key, out_key, kernel_size, dilation, transpose)
        cached = self._kernel_maps.get(cache_key)
        if cached is not None:
            return cached
        if transpose:
            kernel_map = self.kernel_map(out_key, in_key, kernel_size, dilation).transposed()
        else:
            step = tuple(s * d for s, d in zip(in_key.tensor_stride, dilation, strict=True))
            offsets = kernel_offsets(kernel_size, step)
            same_set = in_key == out_key
            out_coordinates = None if same_set else self.coordinates(out_key)
            reach = tuple(r + s for r, s in zip(kernel_reach(kernel_size, step), out_key.tensor_stride, strict=True))
            index = self._index(in_key, reach, None if same_set else out_key)
            if index.keys.device.type == "cpu":
                kernel_map = build_neighbor_map(
                    index, self.coordinates(in_key), out_coordinates, offsets, in_key.tensor_stride[-1]
                )
            else:
                kernel_map = build_kernel_map(index, out_coordinates, offsets, in_key.tensor_stride[-1])
        self._kernel_maps[cache_key] = kernel_map
        return kernel_map


def _pad(tensor_stride: tuple[int, ...]) -> tuple[int, ...]:
    """How far a set's index box reaches beyond its rows: offsets within it need no rebuilt index."""
    return tuple(DEFAULT_PAD * s for s in tensor_stride)
