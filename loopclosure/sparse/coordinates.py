"""Coordinate sets and kernel maps, with MinkowskiEngine's conventions.

Coordinates are integer rows ``[batch, c0, c1, ..., c_{D-1}]``; a set at tensor stride ``s`` holds multiples
of ``s``. Lookups linearise the rows into int64 keys (batch most significant) and use ``sort`` +
``searchsorted``, so building a kernel map is a handful of vectorised ops per kernel offset and never loops
over points. The manager caches every coordinate set by its key and every kernel map it builds, so the layers
of a network share them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import torch

from loopclosure.sparse import kernels, parallel
from odometry.base.errors import ConfigError, DataError

_INT64_KEY_LIMIT = 2**62  # headroom below 2**63 so that key + offset delta never overflows
# Margin (in units of the tensor stride) around a set's box in its sorted index: kernels up to 2*8+1 wide and
# the parents of strided convolutions fit without rebuilding the index.
_DEFAULT_PAD = 8
_MAP_BLOCK_ROWS = 8192  # rows of the neighbour search per task


@dataclass(frozen=True)
class CoordinateKey:
    """Names one coordinate set of a manager: its tensor stride and a tag (``""`` for the canonical set)."""

    tensor_stride: tuple[int, ...]
    tag: str = ""


def as_tuple(value: int | tuple[int, ...] | list[int], dimension: int, name: str) -> tuple[int, ...]:
    """An int or a per-axis sequence as a tuple of ``dimension`` positive ints."""
    values = (int(value),) * dimension if isinstance(value, int) else tuple(int(v) for v in value)
    if len(values) != dimension or any(v < 1 for v in values):
        raise ConfigError(f"{name} must be a positive int or {dimension} positive ints, got {value!r}")
    return values


@functools.lru_cache(maxsize=64)
def kernel_offsets(kernel_size: tuple[int, ...], step: tuple[int, ...]) -> torch.Tensor:
    """Offsets (kernel_volume, D) in MinkowskiEngine's order: the first spatial axis varies fastest.

    Odd sizes are centred, ``(i - K//2) * step``; even sizes start at the site, ``i * step``, as ME's
    ``kernel_region`` does (so a 2x2x2 kernel with stride 2 gathers the children of a parent). Cached: callers
    must not modify the tensor.
    """
    axes = [(torch.arange(k) - (k // 2 if k % 2 else 0)) * s for k, s in zip(kernel_size, step, strict=True)]
    grids = torch.meshgrid(*reversed(axes), indexing="ij")  # last meshgrid axis = spatial axis 0 = fastest
    return torch.stack([g.reshape(-1) for g in reversed(grids)], dim=1)


def validate_coordinates(coordinates: torch.Tensor, tensor_stride: tuple[int, ...]) -> None:
    """Raise DataError unless ``coordinates`` are integer rows [batch >= 0, multiples of the stride]."""
    if coordinates.dtype.is_floating_point or coordinates.dtype.is_complex or coordinates.dtype == torch.bool:
        raise DataError(
            f"coordinates must be an integer tensor, got {coordinates.dtype}; "
            "floor them with batched_coordinates or sparse_quantize first"
        )
    dimension = len(tensor_stride)
    if coordinates.ndim != 2 or coordinates.shape[1] != dimension + 1:
        raise DataError(
            f"coordinates must be (N, 1+{dimension}) rows [batch, c0..c{dimension - 1}], got {tuple(coordinates.shape)}"
        )
    if coordinates.shape[0] == 0:
        return
    if int(coordinates[:, 0].min()) < 0:
        raise DataError(f"batch column out of range: batch indices must be >= 0, got {int(coordinates[:, 0].min())}")
    stride = torch.tensor(tensor_stride, device=coordinates.device, dtype=coordinates.dtype)
    if bool((torch.remainder(coordinates[:, 1:], stride) != 0).any()):
        raise DataError(f"coordinates must be multiples of the tensor stride {tensor_stride}")


@dataclass(frozen=True)
class Linearizer:
    """Maps integer rows into int64 keys, batch most significant, so sorting keys sorts rows lexicographically.

    The box covers the rows it was built from, widened by ``pad`` on each spatial side, so that adding an
    offset within ``pad`` to a row equals adding ``delta(offset)`` to its key.
    """

    low: torch.Tensor  # (1+D,) int64
    span: torch.Tensor  # (1+D,) int64
    multiplier: torch.Tensor  # (1+D,) int64

    @staticmethod
    def covering(rows: list[torch.Tensor], pad: torch.Tensor | None = None) -> Linearizer:
        stacked = torch.cat([r.to(torch.int64) for r in rows])
        columns = rows[0].shape[1]
        device = rows[0].device
        pad_full = torch.zeros(columns, dtype=torch.int64, device=device)
        if pad is not None:
            pad_full[1:] = pad.to(device=device, dtype=torch.int64)
        if stacked.shape[0] == 0:
            low = torch.zeros(columns, dtype=torch.int64, device=device)
            span = torch.ones(columns, dtype=torch.int64, device=device)
        else:
            low = stacked.min(0).values - pad_full
            span = stacked.max(0).values + pad_full - low + 1
        spans = [int(v) for v in span.cpu()]
        total = 1
        multipliers = []
        for s in reversed(spans):
            multipliers.append(total)
            total *= s
        if total >= _INT64_KEY_LIMIT:
            raise DataError(f"coordinates span {spans} (batch, axes) too large to linearise into int64 keys")
        multiplier = torch.tensor(list(reversed(multipliers)), dtype=torch.int64, device=device)
        return Linearizer(low, span, multiplier)

    def keys(self, rows: torch.Tensor) -> torch.Tensor:
        return ((rows.to(torch.int64) - self.low) * self.multiplier).sum(1)

    def delta(self, offsets: torch.Tensor) -> torch.Tensor:
        """Key change of each spatial offset row (K, D)."""
        return (offsets.to(self.multiplier.device, torch.int64) * self.multiplier[1:]).sum(1)

    def rows(self, keys: torch.Tensor) -> torch.Tensor:
        """Inverse of ``keys``."""
        remainder = keys.clone()
        columns = []
        for multiplier in self.multiplier:
            columns.append(torch.div(remainder, multiplier, rounding_mode="floor"))
            remainder = remainder - columns[-1] * multiplier
        return torch.stack(columns, 1) + self.low


class KernelMap:
    """The pairs of a convolution: output row ``o`` takes input row ``neighbors[o, k]`` through kernel slice k.

    Two equivalent forms, each built from the other when first asked for: the neighbour table (n_out, volume)
    int32, -1 where the input site is missing (the CPU kernels' form), and per offset k the pairs
    ``out[out_maps[k]] += in[in_maps[k]] @ W[k]`` (the form of the CUDA path and of pair counts). For every
    offset an output row appears at most once (and an input row at most once), which makes the per-offset
    scatter collision free, hence deterministic on every device. ``identity`` names the offset whose pairs are
    (i, i) for all rows (the centre of a submanifold convolution); in the per-offset form its maps are left
    empty and the convolution uses a plain matmul for it.
    """

    def __init__(
        self,
        n_in: int,
        n_out: int,
        volume: int,
        identity: int | None = None,
        neighbors: np.ndarray | None = None,
        in_maps: list[torch.Tensor] | None = None,
        out_maps: list[torch.Tensor] | None = None,
        device: torch.device | str = "cpu",
    ):
        if neighbors is None and in_maps is None:
            raise ConfigError("a kernel map needs its neighbour table or its per-offset pairs")
        self.n_in, self.n_out, self.identity, self.device = n_in, n_out, identity, torch.device(device)
        self._volume = volume
        self._neighbors = neighbors
        self._in_maps, self._out_maps = in_maps, out_maps
        self._transposed: KernelMap | None = None

    @property
    def kernel_volume(self) -> int:
        return self._volume

    @property
    def neighbors(self) -> np.ndarray:
        """(n_out, volume) int32 input rows, -1 where the neighbour is missing (identity column filled)."""
        if self._neighbors is None:
            table = np.full((self.n_out, self._volume), -1, dtype=np.int32)
            for k, (sources, targets) in enumerate(zip(self._in_maps, self._out_maps, strict=True)):
                table[targets.cpu().numpy(), k] = sources.cpu().numpy()
            if self.identity is not None:
                table[:, self.identity] = np.arange(self.n_out, dtype=np.int32)
            self._neighbors = table
        return self._neighbors

    def _pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if self._in_maps is None:
            sources, targets, bounds = (torch.from_numpy(a) for a in kernels.offset_pairs(self._neighbors))
            empty = torch.zeros(0, dtype=torch.int64)
            spans = [(int(bounds[k]), int(bounds[k + 1])) for k in range(self._volume)]
            self._in_maps = [empty if k == self.identity else sources[a:b] for k, (a, b) in enumerate(spans)]
            self._out_maps = [empty if k == self.identity else targets[a:b] for k, (a, b) in enumerate(spans)]
        return self._in_maps, self._out_maps

    @property
    def in_maps(self) -> list[torch.Tensor]:
        return self._pairs()[0]

    @property
    def out_maps(self) -> list[torch.Tensor]:
        return self._pairs()[1]

    @functools.cached_property
    def pair_count(self) -> int:
        """Pairs of all offsets, the identity offset counting every row."""
        return sum(self.pair_counts())

    def pair_counts(self) -> list[int]:
        """Number of (input, output) pairs per offset, the identity offset counting every row."""
        if self._neighbors is not None:
            return [int(c) for c in (self._neighbors >= 0).sum(0)]
        return [self.n_out if k == self.identity else int(m.numel()) for k, m in enumerate(self.in_maps)]

    def transposed(self) -> KernelMap:
        """The map of the transposed operation (input and output swapped), built once."""
        if self._transposed is None:
            if self._neighbors is not None:
                table = kernels.transpose_table(self._neighbors, self.n_in)
                self._transposed = KernelMap(self.n_out, self.n_in, self._volume, self.identity, neighbors=table)
            else:
                self._transposed = KernelMap(
                    self.n_out, self.n_in, self._volume, self.identity, None, self._out_maps, self._in_maps, self.device
                )
            self._transposed._transposed = self
        return self._transposed


@dataclass(frozen=True)
class SortedIndex:
    """A coordinate set's rows as sorted int64 keys: ``keys[j]`` is the key of row ``order[j]``."""

    linearizer: Linearizer
    keys: torch.Tensor
    order: torch.Tensor
    pad: tuple[int, ...]

    @staticmethod
    def build(coordinates: torch.Tensor, pad: tuple[int, ...]) -> SortedIndex:
        linearizer = Linearizer.covering([coordinates], pad=torch.tensor(pad))
        keys, order = torch.sort(linearizer.keys(coordinates))
        return SortedIndex(linearizer, keys, order, pad)

    @functools.cached_property
    def hash_table(self) -> tuple[np.ndarray, np.ndarray, np.uint64]:
        """The keys in a hash table (CPU), for ``neighbor_table``."""
        return kernels.hash_table(self.keys.numpy(), self.order.to(torch.int32).numpy())

    def contains_box(self, bounds: tuple[torch.Tensor, torch.Tensor] | None, reach: torch.Tensor) -> bool:
        """Whether rows within ``bounds`` (per-column min, max; None: no rows) moved by up to ``reach`` per spatial
        axis stay inside the box."""
        if bounds is None:
            return True
        reach = reach.to(self.linearizer.low.device)
        low = self.linearizer.low.clone()
        high = low + self.linearizer.span - 1
        low[1:] += reach
        high[1:] -= reach
        return bool((bounds[0] >= low).all()) and bool((bounds[1] <= high).all())


def _offset_columns(offsets: torch.Tensor) -> dict[tuple[int, ...], list[int]]:
    """Offset indices grouped by all but the last spatial component, each group sorted by the last one."""
    columns: dict[tuple[int, ...], list[int]] = {}
    for k, row in enumerate(offsets.tolist()):
        columns.setdefault(tuple(row[:-1]), []).append(k)
    last = offsets[:, -1].tolist()
    for ks in columns.values():
        ks.sort(key=lambda k: last[k])
    return columns


def build_kernel_map(
    index: SortedIndex,
    out_coordinates: torch.Tensor | None,
    offsets: torch.Tensor,
    last_axis_step: int,
) -> KernelMap:
    """Pairs (i, o) with ``in[i] == out[o] + offsets[k]`` (same batch) for every offset k.

    ``out_coordinates=None`` means the output set is the indexed set itself (submanifold): the zero offset is
    the identity, and for a point-symmetric kernel the pairs of ``-offset`` are those of ``offset`` swapped.
    Offsets sharing all but the last component form a column: one ``searchsorted`` finds the first of them,
    and because no key of the set lies strictly between two offsets ``last_axis_step`` apart on the last axis,
    the position of the next is the current one plus whether it was hit.
    """
    same_set = out_coordinates is None
    keys, order = index.keys, index.order
    n_in = keys.shape[0]
    device = keys.device
    offsets = offsets.to(device)
    volume = offsets.shape[0]
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    identity = None
    if same_set:
        zero = (offsets == 0).all(1).nonzero().flatten()
        identity = int(zero[0]) if zero.numel() else None
        out_keys, out_rows, n_out = keys, order, n_in
    else:
        out_keys = index.linearizer.keys(out_coordinates)
        n_out = out_coordinates.shape[0]
        out_rows = torch.arange(n_out, device=device)
    in_maps: list[torch.Tensor | None] = [None] * volume
    out_maps: list[torch.Tensor | None] = [None] * volume
    if identity is not None:
        in_maps[identity] = out_maps[identity] = empty
    if n_in == 0 or n_out == 0:
        return KernelMap(n_in, n_out, volume, identity, None, [empty] * volume, [empty] * volume, device)
    mirror = _mirror(offsets) if same_set else None
    deltas = index.linearizer.delta(offsets).tolist()
    last_components = offsets[:, -1].tolist()
    for ks in _offset_columns(offsets).values():
        if all(in_maps[k] is not None for k in ks):
            continue  # filled as the mirror of an earlier column
        position, previous = None, 0
        for k in ks:
            last = last_components[k]
            query = out_keys + deltas[k]
            if position is None or last - previous != last_axis_step:
                position = _searchsorted(keys, query)
            previous = last
            if k == identity:
                position = position + 1  # a row always finds itself
                continue
            clamped = position.clamp(max=n_in - 1)
            hit = keys.index_select(0, clamped) == query
            found = hit.nonzero().flatten()
            sources = order.index_select(0, clamped.index_select(0, found))
            targets = out_rows.index_select(0, found)
            in_maps[k], out_maps[k] = _by_source_row(sources, targets, n_in)
            position = position + hit
            if mirror is not None and in_maps[mirror[k]] is None:
                in_maps[mirror[k]], out_maps[mirror[k]] = _by_source_row(targets, sources, n_out)
    return KernelMap(n_in, n_out, volume, identity, None, in_maps, out_maps, device)


def build_neighbor_map(index: SortedIndex, in_coordinates: torch.Tensor, out_coordinates: torch.Tensor | None, offsets):
    """The CPU form of ``build_kernel_map``: every (output row, offset) looked up in the input set's hash table."""
    same_set = out_coordinates is None
    n_in = in_coordinates.shape[0]
    query = index.linearizer.keys(in_coordinates if same_set else out_coordinates).numpy()
    n_out, volume = query.shape[0], offsets.shape[0]
    identity = None
    if same_set:
        zero = (offsets == 0).all(1).nonzero().flatten()
        identity = int(zero[0]) if zero.numel() else None
    table = np.full((n_out, volume), -1, dtype=np.int32)
    if n_in and n_out:
        keys, rows, shift = index.hash_table
        deltas = index.linearizer.delta(offsets).numpy()
        # Within one set, row j is row i's neighbour at -d exactly when i is j's at d: look up one of each pair.
        mirror = _mirror(offsets) if same_set else None
        columns = np.array([k for k in range(volume) if mirror is None or k <= mirror[k]], dtype=np.int64)
        spans = parallel.blocks(n_out, _MAP_BLOCK_ROWS)
        parallel.run_blocks(
            spans, lambda a, b: kernels.neighbor_table(keys, rows, shift, query, deltas, columns, table, a, b)
        )
        if mirror is not None:
            pairs = np.array([(k, mirror[k]) for k in columns if mirror[k] != k], dtype=np.int64).reshape(-1, 2)
            kernels.mirror_columns(table, pairs)
    return KernelMap(n_in, n_out, volume, identity, neighbors=table)


def _by_source_row(sources: torch.Tensor, targets: torch.Tensor, n_sources: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The pairs reordered by ascending source row, so the convolution gathers its rows in memory order.

    Sources are unique within an offset, so this is a scatter into a row mask instead of a sort.
    """
    present = torch.zeros(n_sources, dtype=torch.bool, device=sources.device).index_fill_(0, sources, True)
    partner = torch.empty(n_sources, dtype=targets.dtype, device=targets.device).index_copy_(0, sources, targets)
    rows = present.nonzero().flatten()
    return rows, partner.index_select(0, rows)


def _searchsorted(keys: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """``torch.searchsorted`` (left); on CPU numpy's, which is several times faster for sorted queries."""
    if keys.device.type == "cpu":
        return torch.from_numpy(np.searchsorted(keys.numpy(), query.numpy()))
    return torch.searchsorted(keys, query)


def _mirror(offsets: torch.Tensor) -> list[int] | None:
    """For each offset the index of its negation, when the offset set is point-symmetric."""
    lookup = {tuple(row): k for k, row in enumerate(offsets.tolist())}
    mirror = [lookup.get(tuple(-v for v in row)) for row in offsets.tolist()]
    return None if any(m is None for m in mirror) else mirror


def unique_rows(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted unique rows and, for every input row, the index of its unique row."""
    if rows.shape[0] == 0:
        return rows, torch.zeros(0, dtype=torch.int64, device=rows.device)
    linearizer = Linearizer.covering([rows])
    keys, inverse = torch.unique(linearizer.keys(rows), sorted=True, return_inverse=True)
    return linearizer.rows(keys).to(rows.dtype), inverse


def strided_coordinates(coordinates: torch.Tensor, out_stride: tuple[int, ...]) -> torch.Tensor:
    """Floor-parents ``floor(c / s) * s`` of every row (floor for negatives too), unique and sorted."""
    stride = torch.tensor(out_stride, dtype=coordinates.dtype, device=coordinates.device)
    parents = coordinates.clone()
    parents[:, 1:] = torch.div(coordinates[:, 1:], stride, rounding_mode="floor") * stride
    return unique_rows(parents)[0]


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
        index = SortedIndex.build(coordinates, tuple(_DEFAULT_PAD * s for s in tensor_stride))
        if bool((index.keys[1:] == index.keys[:-1]).any()):
            raise DataError("coordinates hold duplicate rows; merge them with sparse_quantize first")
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
        parents = strided_coordinates(self.coordinates(key), out_stride)
        canonical = CoordinateKey(out_stride)
        existing = self._sets.get(canonical)
        if existing is not None and existing.shape == parents.shape and torch.equal(existing, parents):
            out_key = canonical
        else:
            out_key = self.insert(parents, out_stride)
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

    def _bounds(self, key: CoordinateKey) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per-column (min, max) of a set's rows, int64, computed once (None for an empty set)."""
        if key not in self._set_bounds:
            rows = self.coordinates(key).to(torch.int64)
            self._set_bounds[key] = (rows.min(0).values, rows.max(0).values) if rows.shape[0] else None
        return self._set_bounds[key]

    def _index(self, key: CoordinateKey, reach: torch.Tensor, out_key: CoordinateKey | None) -> SortedIndex:
        """The set's sorted index, rebuilt with a wider box if rows moved by ``reach`` could leave it."""
        index = self._indices.get(key)
        coordinates = self.coordinates(key)
        if index is None or not index.contains_box(self._bounds(key), reach):
            pad = tuple(max(int(r), p) for r, p in zip(reach, index.pad if index else reach.tolist(), strict=True))
            index = self._indices[key] = SortedIndex.build(coordinates, pad)
        if out_key is not None and not index.contains_box(self._bounds(out_key), reach):
            out_coordinates = self.coordinates(out_key)
            # an unrelated output set: a one-off box covering both
            linearizer = Linearizer.covering([coordinates, out_coordinates], pad=reach)
            keys, order = torch.sort(linearizer.keys(coordinates))
            return SortedIndex(linearizer, keys, order, tuple(reach.tolist()))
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
            reach = offsets.abs().max(0).values + torch.tensor(out_key.tensor_stride)
            index = self._index(in_key, reach, None if same_set else out_key)
            if index.keys.device.type == "cpu":
                kernel_map = build_neighbor_map(index, self.coordinates(in_key), out_coordinates, offsets)
            else:
                kernel_map = build_kernel_map(index, out_coordinates, offsets, in_key.tensor_stride[-1])
        self._kernel_maps[cache_key] = kernel_map
        return kernel_map
