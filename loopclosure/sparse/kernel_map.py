"""Kernel maps: for every output row and kernel offset, the input row it takes (or none).

Built from the sets' sorted keys: on CPU by merging the output rows' keys with the input set's, one cursor per
offset (``build_neighbor_map``), on CUDA with one ``searchsorted`` per column of offsets (``build_kernel_map``);
either form gives the other on demand.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from loopclosure.sparse import kernels, parallel
from loopclosure.sparse.keys import SortedIndex
from odometry.base.errors import ConfigError

_MAP_BLOCK_ROWS = 8192  # output rows (sorted positions) of the neighbour search per task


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


@functools.lru_cache(maxsize=64)
def kernel_reach(kernel_size: tuple[int, ...], step: tuple[int, ...]) -> tuple[int, ...]:
    """The largest |offset| along each axis of ``kernel_offsets(kernel_size, step)``."""
    return tuple(kernel_offsets(kernel_size, step).abs().max(0).values.tolist())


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
        self._pair_arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._pieces: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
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

    def pair_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All offsets' pairs as int64 arrays (sources, targets, bounds) on the CPU: offset k's pairs are
        ``[bounds[k], bounds[k + 1])``, by ascending target (the identity offset's may be empty)."""
        if self._pair_arrays is None:
            if self._neighbors is not None:
                self._pair_arrays = kernels.offset_pairs(self._neighbors)
            else:
                sources = [m.cpu().numpy().astype(np.int64, copy=False) for m in self._in_maps]
                targets = [m.cpu().numpy().astype(np.int64, copy=False) for m in self._out_maps]
                bounds = np.zeros(self._volume + 1, dtype=np.int64)
                np.cumsum([len(m) for m in sources], out=bounds[1:])
                self._pair_arrays = (np.concatenate(sources), np.concatenate(targets), bounds)
        return self._pair_arrays

    def convolution_pieces(self, tasks: int, piece_rows: int) -> tuple[np.ndarray, np.ndarray]:
        """The CPU convolution's ``tasks`` tasks of about equal work (``kernels.balanced_task_bounds``) and their
        pieces (``kernels.convolution_pieces``), built once per size."""
        key = (tasks, piece_rows)
        if key not in self._pieces:
            _, targets, bounds = self.pair_arrays()
            identity = -1 if self.identity is None else self.identity
            rows = kernels.balanced_task_bounds(targets, bounds, identity, self.n_out, tasks, parallel.ROW_ALIGN)
            self._pieces[key] = kernels.convolution_pieces(targets, bounds, identity, self.n_out, rows, piece_rows)
        return self._pieces[key]

    def _pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if self._in_maps is None:
            sources, targets, bounds = (torch.from_numpy(a) for a in self.pair_arrays())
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
        if self._neighbors is not None:
            return int(np.count_nonzero(self._neighbors >= 0))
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


def build_neighbor_map(
    index: SortedIndex,
    in_coordinates: torch.Tensor,
    out_coordinates: torch.Tensor | None,
    offsets: torch.Tensor,
    last_axis_step: int,
) -> KernelMap:
    """The CPU form of ``build_kernel_map``: the output rows' keys, sorted, merged with the input set's sorted
    keys, one cursor per column of offsets (``last_axis_step``: the input set's stride on the last axis)."""
    same_set = out_coordinates is None
    n_in = in_coordinates.shape[0]
    n_out = n_in if same_set else out_coordinates.shape[0]
    volume = offsets.shape[0]
    identity = None
    if same_set:
        zero = (offsets == 0).all(1).nonzero().flatten()
        identity = int(zero[0]) if zero.numel() else None
    table = np.full((n_out, volume), -1, dtype=np.int32)
    if n_in and n_out:
        keys, rows = index.keys.numpy(), index.rows32
        if same_set:
            query_keys, query_rows = keys, rows
        else:
            query_keys, query_rows = _sorted_keys(index.linearizer.keys(out_coordinates).numpy())
        deltas = index.linearizer.delta(offsets).numpy()
        members, heads, mirror_pairs = _lookup_plan(*_offsets_key(offsets), same_set, last_axis_step)
        spans = parallel.blocks(n_out, _MAP_BLOCK_ROWS)
        parallel.run_blocks(
            spans,
            lambda a, b: kernels.sorted_neighbor_table(
                keys, rows, query_keys, query_rows, deltas, members, heads, table, a, b
            ),
        )
        if len(mirror_pairs):
            kernels.mirror_columns(table, mirror_pairs)
    return KernelMap(n_in, n_out, volume, identity, neighbors=table)


@functools.lru_cache(maxsize=64)
def _lookup_plan(
    shape: tuple[int, ...], data: bytes, same_set: bool, last_axis_step: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which offsets ``sorted_neighbor_table`` looks up, in what order, and which it chains.

    Offsets go column by column (all but the last component equal), ascending on the last axis; an offset one
    ``last_axis_step`` beyond the previous one is chained to it. Within one set, row j is row i's neighbour at
    -d exactly when i is j's at d: only one of each pair of mirrored columns is looked up (of the central
    column, its non-negative half), and the pairs (looked up, mirror) fill the rest.
    """
    offsets = torch.from_numpy(np.frombuffer(data, dtype=np.int64).reshape(shape).copy())
    rows = offsets.tolist()
    mirror = _mirror_of_rows(shape, data) if same_set else None
    members: list[int] = []
    heads: list[bool] = []
    for prefix, ks in _offset_columns(offsets).items():
        if mirror is not None:
            negated = tuple(-v for v in prefix)
            if prefix > negated:
                continue  # the mirror of a column looked up
            if prefix == negated:
                ks = [k for k in ks if rows[k][-1] >= 0]
        for position, k in enumerate(ks):
            members.append(k)
            heads.append(position == 0 or rows[k][-1] - rows[ks[position - 1]][-1] != last_axis_step)
    pairs = [] if mirror is None else [(k, mirror[k]) for k in members if mirror[k] != k]
    return (
        np.array(members, dtype=np.int64),
        np.array(heads, dtype=np.bool_),
        np.array(pairs, dtype=np.int64).reshape(-1, 2),
    )


def _sorted_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``keys`` ascending and the int32 row of each (strided output sets are built sorted: no sort then)."""
    if len(keys) < 2 or bool((keys[1:] >= keys[:-1]).all()):
        return keys, np.arange(len(keys), dtype=np.int32)
    order = np.argsort(keys, kind="stable")
    return keys[order], order.astype(np.int32)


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


def _offsets_key(offsets: torch.Tensor) -> tuple[tuple[int, ...], bytes]:
    """(shape, int64 bytes) of an offset set: a key for the caches of what depends on the offsets alone."""
    rows = offsets.cpu().to(torch.int64).numpy()
    return rows.shape, rows.tobytes()


def _mirror(offsets: torch.Tensor) -> list[int] | None:
    """For each offset the index of its negation, when the offset set is point-symmetric."""
    return _mirror_of_rows(*_offsets_key(offsets))


@functools.lru_cache(maxsize=64)
def _mirror_of_rows(shape: tuple[int, ...], data: bytes) -> list[int] | None:
    rows = np.frombuffer(data, dtype=np.int64).reshape(shape).tolist()
    lookup = {tuple(row): k for k, row in enumerate(rows)}
    mirror = [lookup.get(tuple(-v for v in row)) for row in rows]
    return None if any(m is None for m in mirror) else mirror
