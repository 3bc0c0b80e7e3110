"""The engine's CPU kernels, compiled with numba: coordinate hashing, neighbour tables, gathers and scatters.

Each kernel works on a range of rows ``[start, stop)`` and releases the GIL, so ``parallel.run_blocks`` can
share the rows of one call between worker threads. No kernel reduces across rows of another block: a row's
result is computed by one thread in a fixed order (offsets ascending, then input channels ascending), so it is
the same whatever the number of threads. Sums over rows (kernel gradients) go into one partial result per
block, added in block order by the caller.

Float kernels allow fused multiply-adds (``fastmath={"contract"}``): the compiled code, hence the rounding, is
fixed on a machine; another CPU may round the last bit differently, as its BLAS would.
"""

from __future__ import annotations

import numba
import numpy as np

from loopclosure.sparse.blas import gemm_rows

_JIT = dict(cache=True, nogil=True)
_JIT_FLOAT = dict(cache=True, nogil=True, fastmath={"contract"})

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: cells of neighbouring points spread over the table


@numba.njit(**_JIT)
def sorted_neighbor_table(keys, rows, query_keys, query_rows, deltas, members, heads, out, start, stop):
    """``out[query_rows[p], k]`` = the row whose key is ``query_keys[p] + deltas[k]``, or -1, for the positions p
    in [start, stop) of the ascending ``query_keys`` and the offsets k in ``members``.

    ``keys`` ascending, ``rows[j]`` the row of ``keys[j]``. A merge of sorted lists, so the keys are read in
    order (1.65x faster than a hash lookup per pair on 25k LiDAR voxels, whose random probes miss the cache).
    Where ``heads[m]`` is False, offset ``members[m]`` is ``members[m - 1]`` moved one stride of the set along
    the last axis: no key lies strictly between their targets, so its position is the previous one plus
    whether that was hit, and only each head keeps a cursor (one per column of a 5x5x5 kernel, not per offset).
    """
    n = keys.shape[0]
    cursors = np.empty(members.shape[0], dtype=np.int64)
    for m in range(members.shape[0]):
        if heads[m]:
            cursors[m] = np.searchsorted(keys, query_keys[start] + deltas[members[m]])
    for p in range(start, stop):
        query = query_keys[p]
        row = query_rows[p]
        j = 0
        for m in range(members.shape[0]):
            k = members[m]
            target = query + deltas[k]
            if heads[m]:
                j = cursors[m]
                while j < n and keys[j] < target:
                    j += 1
                cursors[m] = j
            if j < n and keys[j] == target:
                out[row, k] = rows[j]
                j += 1
            else:
                out[row, k] = -1


@numba.njit(**_JIT)
def mirror_columns(table, pairs):
    """For each (k, m) of ``pairs`` (offset m is minus offset k, within one set): ``table[j, m] = i`` where
    ``table[i, k] = j``, which fills column m without looking it up."""
    for p in range(pairs.shape[0]):
        k, m = pairs[p, 0], pairs[p, 1]
        for i in range(table.shape[0]):
            j = table[i, k]
            if j >= 0:
                table[j, m] = i


@numba.njit(**_JIT)
def transpose_table(neighbors, n_in):
    """The table of the transposed map: ``out[j, k] = i`` where ``neighbors[i, k] = j`` (unique per offset)."""
    out = np.full((n_in, neighbors.shape[1]), -1, dtype=np.int32)
    for i in range(neighbors.shape[0]):
        for k in range(neighbors.shape[1]):
            j = neighbors[i, k]
            if j >= 0:
                out[j, k] = i
    return out


@numba.njit(**_JIT)
def offset_pairs(neighbors):
    """Every offset's (source, target) pairs by ascending target, concatenated: (sources, targets, bounds);
    offset k's pairs are ``[bounds[k], bounds[k + 1])``."""
    n, volume = neighbors.shape
    bounds = np.zeros(volume + 1, dtype=np.int64)
    for i in range(n):
        for k in range(volume):
            if neighbors[i, k] >= 0:
                bounds[k + 1] += 1
    for k in range(volume):
        bounds[k + 1] += bounds[k]
    fill = bounds[:-1].copy()
    sources = np.empty(bounds[volume], dtype=np.int64)
    targets = np.empty(bounds[volume], dtype=np.int64)
    for i in range(n):
        for k in range(volume):
            j = neighbors[i, k]
            if j >= 0:
                sources[fill[k]] = j
                targets[fill[k]] = i
                fill[k] += 1
    return sources, targets, bounds


@numba.njit(**_JIT)
def gather_rows(features, rows, start, stop, out):
    """``out[p - start] = features[rows[p]]`` for p in [start, stop)."""
    for p in range(start, stop):
        source = features[rows[p]]
        target = out[p - start]
        for c in range(source.shape[0]):
            target[c] = source[c]


@numba.njit(**_JIT)
def scatter_add_rows(out, rows, start, stop, values):
    """``out[rows[p]] += values[p - start]`` for p in [start, stop), in order of p (2.4x faster than
    ``index_add_`` for 32-channel rows)."""
    for p in range(start, stop):
        target = out[rows[p]]
        source = values[p - start]
        for c in range(target.shape[0]):
            target[c] += source[c]


@numba.njit(**_JIT)
def balanced_task_bounds(targets, bounds, identity, n_out, tasks, align):
    """Row bounds (tasks + 1,) of ``tasks`` runs of output rows that carry about equal shares of a convolution's
    pairs (the identity offset counts one per row), each bound a multiple of ``align`` but the last.

    Rows differ in how many neighbours they have (the ground is denser than a facade's top), so runs of equal
    rows left one worker idle at the end of a layer: 0.88 of two workers' time on the full network."""
    work = np.zeros(n_out + 1, dtype=np.int64)
    for k in range(bounds.shape[0] - 1):
        if k != identity:
            for p in range(bounds[k], bounds[k + 1]):
                work[targets[p] + 1] += 1
    if identity >= 0:
        for i in range(n_out):
            work[i + 1] += 1
    for i in range(n_out):
        work[i + 1] += work[i]
    out = np.empty(tasks + 1, dtype=np.int64)
    out[0] = 0
    row = 0
    for t in range(1, tasks):
        share = (work[n_out] * t + tasks - 1) // tasks
        while row < n_out and work[row] < share:
            row += 1
        out[t] = min(max((row + align // 2) // align * align, out[t - 1]), n_out)
    out[tasks] = n_out
    return out


@numba.njit(**_JIT)
def convolution_pieces(targets, bounds, identity, n_out, task_bounds, piece_rows):
    """Cut a per-offset convolution into tasks, task t the output rows [task_bounds[t], task_bounds[t + 1]), each
    a list of pieces of at most ``piece_rows`` pairs: (pieces (P, 3) int64 rows (offset, first, end),
    task_starts (T + 1,)).

    A task takes first the identity offset's rows (first and end are then output rows: the product goes straight
    onto them), then each other offset's pairs whose targets lie in the task's rows, offsets ascending.
    ``targets`` ascend within each offset, so those pairs are one run; the tasks share no output row, so they
    can run at once without a barrier between offsets.
    """
    volume = bounds.shape[0] - 1
    n_tasks = task_bounds.shape[0] - 1
    splits = np.empty((volume, n_tasks + 1), dtype=np.int64)
    for k in range(volume):
        position = bounds[k]
        splits[k, 0] = position
        for t in range(1, n_tasks):
            while position < bounds[k + 1] and targets[position] < task_bounds[t]:
                position += 1
            splits[k, t] = position
        splits[k, n_tasks] = bounds[k + 1]
    count = 0
    for t in range(n_tasks):
        rows = task_bounds[t + 1] - task_bounds[t]
        if identity >= 0:
            count += (rows + piece_rows - 1) // piece_rows
        for k in range(volume):
            if k != identity:
                count += (splits[k, t + 1] - splits[k, t] + piece_rows - 1) // piece_rows
    pieces = np.empty((count, 3), dtype=np.int64)
    task_starts = np.empty(n_tasks + 1, dtype=np.int64)
    p = 0
    for t in range(n_tasks):
        task_starts[t] = p
        if identity >= 0:
            end = task_bounds[t + 1]
            for start in range(task_bounds[t], end, piece_rows):
                pieces[p, 0], pieces[p, 1], pieces[p, 2] = identity, start, min(start + piece_rows, end)
                p += 1
        for k in range(volume):
            if k == identity:
                continue
            for start in range(splits[k, t], splits[k, t + 1], piece_rows):
                pieces[p, 0], pieces[p, 1], pieces[p, 2] = k, start, min(start + piece_rows, splits[k, t + 1])
                p += 1
    task_starts[n_tasks] = p
    return pieces, task_starts


@numba.njit(**_JIT)
def convolve_pieces(gemm, features, kernel, sources, targets, pieces, first, last, identity, out, scratch):
    """The pieces [first, last) of ``convolution_pieces``: an identity piece multiplies its rows of
    ``features`` by ``kernel[identity]`` straight into the same rows of ``out``; any other gathers its pairs'
    source rows, multiplies them by the offset's slice and adds the products onto the target rows in pair
    order. ``scratch``: this thread's (gathered, products, sizes, scalars) buffers (``gemm_rows``)."""
    gathered, values, sizes, scalars = scratch
    for p in range(first, last):
        k, start, stop = pieces[p, 0], pieces[p, 1], pieces[p, 2]
        if k == identity:
            gemm_rows(gemm, features[start:], kernel[k], out[start:], stop - start, sizes, scalars)
            continue
        gather_rows(features, sources, start, stop, gathered)
        gemm_rows(gemm, gathered, kernel[k], values, stop - start, sizes, scalars)
        scatter_add_rows(out, targets, start, stop, values)


@numba.njit(**_JIT_FLOAT)
def convolve_rows(features, kernel, neighbors, out, start, stop):
    """``out[i] = sum_k features[neighbors[i, k]] @ kernel[k]`` for rows i in [start, stop), directly.

    For narrow layers, where the products are too small for BLAS to pay off.
    """
    volume, c_in, c_out = kernel.shape
    for i in range(start, stop):
        row = out[i]
        for c in range(c_out):
            row[c] = 0.0
        for k in range(volume):
            j = neighbors[i, k]
            if j < 0:
                continue
            weights = kernel[k]
            source = features[j]
            for a in range(c_in):
                value = source[a]
                w = weights[a]
                for c in range(c_out):
                    row[c] += value * w[c]


@numba.njit(**_JIT_FLOAT)
def convolve_rows_in_eights(features, kernel, neighbors, out, start, stop):
    """``convolve_rows`` for 8 or 16 output channels (a multiple of 8): same sums in the same order, bit for bit.

    Eight outputs accumulate in scalars that stay in registers; the loop over 8 or 16 channels of the general
    kernel is too short for the compiler to vectorise (measured on the shipped model's layers: 1.3-2.7x faster
    at 8 and 16 channels, slower from 32 on).
    """
    volume, c_in, c_out = kernel.shape
    zero = np.float32(0.0)
    for i in range(start, stop):
        for c0 in range(0, c_out, 8):
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = zero
            for k in range(volume):
                j = neighbors[i, k]
                if j < 0:
                    continue
                source = features[j]
                weights = kernel[k]
                for a in range(c_in):
                    value = source[a]
                    w = weights[a, c0 : c0 + 8]
                    s0 += value * w[0]
                    s1 += value * w[1]
                    s2 += value * w[2]
                    s3 += value * w[3]
                    s4 += value * w[4]
                    s5 += value * w[5]
                    s6 += value * w[6]
                    s7 += value * w[7]
            row = out[i, c0 : c0 + 8]
            row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7] = s0, s1, s2, s3, s4, s5, s6, s7


@numba.njit(**_JIT_FLOAT)
def kernel_gradient_rows(features, grad_out, neighbors, partial, start, stop):
    """``partial[k] = sum_i outer(features[neighbors[i, k]], grad_out[i])`` over rows i in [start, stop)."""
    volume, c_in, c_out = partial.shape
    for k in range(volume):
        block = partial[k]
        for a in range(c_in):
            for c in range(c_out):
                block[a, c] = 0.0
        for i in range(start, stop):
            j = neighbors[i, k]
            if j < 0:
                continue
            source = features[j]
            grad = grad_out[i]
            for a in range(c_in):
                value = source[a]
                w = block[a]
                for c in range(c_out):
                    w[c] += value * grad[c]


@numba.njit(**_JIT)
def _same_row(cells, i, j):
    for d in range(cells.shape[1]):
        if cells[i, d] != cells[j, d]:
            return False
    return True


@numba.njit(**_JIT)
def first_occurrence(cells):
    """Unique rows of ``cells`` (N, D) int64 in order of first occurrence: (first point of each, voxel of each point).

    Rows are hashed whole (no linearisation into one key, which would overflow for far-apart cells).
    """
    n, dims = cells.shape
    bits = 4
    while (1 << bits) < 2 * n:
        bits += 1
    shift = np.uint64(64 - bits)
    mask = (1 << bits) - 1
    table_point = np.full(1 << bits, -1, dtype=np.int64)
    table_voxel = np.empty(1 << bits, dtype=np.int64)
    first = np.empty(n, dtype=np.int64)
    voxel = np.empty(n, dtype=np.int64)
    count = 0
    for i in range(n):
        h = np.uint64(0)
        for d in range(dims):
            h = (h ^ np.uint64(cells[i, d])) * _GOLDEN
        slot = np.int64(h >> shift)
        while table_point[slot] >= 0 and not _same_row(cells, table_point[slot], i):
            slot = (slot + 1) & mask
        if table_point[slot] < 0:
            table_point[slot] = i
            table_voxel[slot] = count
            first[count] = i
            count += 1
        voxel[i] = table_voxel[slot]
    return first[:count].copy(), voxel


@numba.njit(**_JIT)
def voxel_means(values, voxel, count):
    """Mean of ``values`` per voxel, summed in point order (as ``np.bincount`` with weights)."""
    sums = np.zeros(count, dtype=np.float64)
    counts = np.zeros(count, dtype=np.int64)
    for i in range(values.shape[0]):
        sums[voxel[i]] += values[i]
        counts[voxel[i]] += 1
    return sums / counts
