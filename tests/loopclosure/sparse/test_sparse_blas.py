"""The CPU convolution's tasks: torch's BLAS called from compiled code, and the cut of a layer into tasks."""

import numpy as np
import pytest
import torch
from _sparse_helpers import random_sites

from loopclosure import sparse as ME


def _input(channels: int, seed: int, density: float) -> ME.SparseTensor:
    coordinates = random_sites(6, 3, density, seed=seed)
    return ME.SparseTensor(
        torch.randn(len(coordinates), channels, generator=torch.Generator().manual_seed(seed)), coordinates
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_blas_products_from_compiled_code_have_torch_mm_bits(dtype):
    from loopclosure.sparse.blas import GEMM, gemm_rows

    if dtype not in GEMM:
        pytest.skip("torch's library exports no Fortran GEMM here")
    g = torch.Generator().manual_seed(3)
    a, w = torch.randn(700, 48, generator=g, dtype=dtype), torch.randn(48, 40, generator=g, dtype=dtype)
    out = np.full((800, 40), 7.0, dtype=a.numpy().dtype)
    gemm_rows(GEMM[dtype], a.numpy(), w.numpy(), out, 650, np.empty(7, np.int32), np.empty(2, out.dtype))
    assert np.array_equal(out[:650], torch.mm(a[:650], w).numpy())
    assert (out[650:] == 7.0).all()  # rows past the count untouched


def test_convolution_pieces_cover_every_pair_once_and_tasks_share_no_output_row():
    from loopclosure.sparse import kernels

    x = _input(2, seed=9, density=0.5)
    manager = x.coordinate_manager
    kernel_map = manager.kernel_map(x.coordinate_key, x.coordinate_key, (3, 3, 3), (1, 1, 1))
    sources, targets, bounds = kernel_map.pair_arrays()
    task_bounds = np.array([0, 40, 80, 85, kernel_map.n_out])  # tasks end inside a piece's stride
    piece_rows = 16
    pieces, task_starts = kernels.convolution_pieces(
        targets, bounds, kernel_map.identity, kernel_map.n_out, task_bounds, piece_rows
    )
    assert len(task_starts) - 1 == len(task_bounds) - 1
    covered = np.zeros(len(sources), dtype=int)
    centre_rows = np.zeros(kernel_map.n_out, dtype=int)
    for t in range(len(task_starts) - 1):
        rows = range(task_bounds[t], task_bounds[t + 1])
        offsets = []
        for k, start, stop in pieces[task_starts[t] : task_starts[t + 1]]:
            assert 0 < stop - start <= piece_rows
            offsets.append(k)
            if k == kernel_map.identity:
                centre_rows[start:stop] += 1
                assert start in rows and stop - 1 in rows
            else:
                assert bounds[k] <= start and stop <= bounds[k + 1]
                assert all(target in rows for target in targets[start:stop])
                covered[start:stop] += 1
        others = [k for k in offsets if k != kernel_map.identity]
        assert offsets[: len(offsets) - len(others)] == [kernel_map.identity] * (len(offsets) - len(others))
        assert others == sorted(others)  # each row: the identity product, then the offsets in ascending order
    identity_pairs = slice(bounds[kernel_map.identity], bounds[kernel_map.identity + 1])
    covered[identity_pairs] += 1  # the identity offset goes by rows, not by its pairs
    assert (covered == 1).all() and (centre_rows == 1).all()


@pytest.mark.parametrize("tasks", [2, 3, 8])
def test_balanced_task_bounds_share_the_pairs_evenly_on_aligned_rows(tasks):
    from loopclosure.sparse import kernels

    # Dense rows first, then nearly isolated ones: equal runs of rows would give the first task most of the pairs.
    sparse_part = random_sites(60, 1, 0.01, seed=3)
    sparse_part[:, 1] += 100
    coordinates = torch.cat([random_sites(12, 1, 0.9, seed=2), sparse_part])
    x = ME.SparseTensor(torch.zeros(len(coordinates), 1), coordinates)
    kernel_map = x.coordinate_manager.kernel_map(x.coordinate_key, x.coordinate_key, (3, 3, 3), (1, 1, 1))
    _, targets, bounds = kernel_map.pair_arrays()
    align = 16
    rows = kernels.balanced_task_bounds(targets, bounds, kernel_map.identity, kernel_map.n_out, tasks, align)
    assert rows[0] == 0 and rows[-1] == kernel_map.n_out and len(rows) == tasks + 1
    assert (np.diff(rows) >= 0).all() and (rows[:-1] % align == 0).all()
    pairs = [targets[bounds[k] : bounds[k + 1]] for k in range(len(bounds) - 1) if k != kernel_map.identity]
    work_per_row = np.bincount(np.concatenate(pairs), minlength=kernel_map.n_out) + 1  # the identity: one per row
    cumulative = np.concatenate([[0], np.cumsum(work_per_row)])
    work = cumulative[rows[1:]] - cumulative[rows[:-1]]
    equal_rows = np.linspace(0, kernel_map.n_out, tasks + 1).astype(int)
    assert (cumulative[equal_rows[1:]] - cumulative[equal_rows[:-1]]).max() > 1.3 * work.sum() / tasks  # the case
    worst_run = np.convolve(work_per_row, np.ones(align, dtype=int), "valid").max()  # one alignment step's work
    assert np.abs(work - work.sum() / tasks).max() <= worst_run


def test_compiled_tasks_give_the_bits_of_the_same_pieces_through_torch_mm(monkeypatch):
    import loopclosure.sparse.blas as blas
    from loopclosure.sparse.conv import gather_mm_scatter

    if torch.float32 not in blas.GEMM:
        pytest.skip("torch's library exports no Fortran GEMM here")
    coordinates = random_sites(14, 2, 0.4, seed=4)
    x = ME.SparseTensor(torch.randn(len(coordinates), 32, generator=torch.Generator().manual_seed(1)), coordinates)
    kernel_map = x.coordinate_manager.kernel_map(x.coordinate_key, x.coordinate_key, (3, 3, 3), (1, 1, 1))
    kernel = torch.randn(27, 32, 24, generator=torch.Generator().manual_seed(2))
    compiled = gather_mm_scatter(x.F, kernel, kernel_map)
    monkeypatch.setattr(blas, "GEMM", {})
    assert torch.equal(compiled, gather_mm_scatter(x.F, kernel, kernel_map))
    reference = x.F.double() @ kernel[13].double()
    for k in range(27):
        if k != 13 and kernel_map.in_maps[k].numel():
            rows = x.F[kernel_map.in_maps[k]].double() @ kernel[k].double()
            reference.index_add_(0, kernel_map.out_maps[k], rows)
    assert torch.allclose(compiled.double(), reference, atol=1e-4)
