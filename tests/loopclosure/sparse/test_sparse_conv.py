"""Sparse convolutions against dense ``conv3d`` / ``conv_transpose3d`` masked to the active sites."""

import numpy as np
import pytest
import torch
from _sparse_helpers import ORIGIN, dense_conv, dense_conv_transpose, dense_of, random_sites, site_mask

from loopclosure import sparse as ME

GRID, BATCH = 6, 3


@pytest.fixture(autouse=True, params=["compiled rows", "blas products", "torch.mm pieces"])
def cpu_path(request, monkeypatch):
    """Every test runs on each CPU path: the compiled row kernel (narrow layers), the per-offset products with
    torch's BLAS called from the compiled tasks, and the same pieces through ``torch.mm`` (where that BLAS
    cannot be called from compiled code)."""
    import loopclosure.sparse.blas as blas
    import loopclosure.sparse.conv as conv

    if request.param != "compiled rows":
        monkeypatch.setattr(conv, "DIRECT_MACS_PER_PAIR", 0)
        monkeypatch.setattr(conv, "DIRECT_MACS", 0)
    if request.param == "torch.mm pieces":
        monkeypatch.setattr(blas, "GEMM", {})
    return request.param


def _input(channels: int, stride: int = 1, seed: int = 0, density: float = 0.3):
    coordinates = random_sites(GRID, BATCH, density, stride=stride, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    features = torch.randn(len(coordinates), channels, generator=g, dtype=torch.float64, requires_grad=True)
    return ME.SparseTensor(features, coordinates, tensor_stride=stride)


def _check_against_dense(out, reference, out_grid, leaves, seed=5):
    """Forward at the output sites equal, and grads of a random linear loss equal for every leaf."""
    mask = site_mask(out, out_grid, BATCH)
    ours = dense_of(out, out_grid, BATCH)
    assert torch.allclose(ours, reference * mask, atol=1e-10)
    weights = torch.randn(out.F.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    weights_dense = dense_of(out.replace_feature(weights), out_grid, BATCH)
    ours_grads = torch.autograd.grad((out.F * weights).sum(), leaves, retain_graph=True)
    dense_grads = torch.autograd.grad((reference * weights_dense).sum(), leaves)
    for a, b in zip(ours_grads, dense_grads, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


@pytest.mark.parametrize(
    ("size", "stride", "channels"),
    [
        (1, 1, (3, 5)),
        (2, 1, (4, 2)),
        (3, 1, (1, 6)),
        (5, 1, (3, 3)),
        (1, 2, (2, 4)),
        (2, 2, (5, 3)),
        (3, 2, (4, 4)),
        (5, 2, (1, 2)),
        (3, 1, (5, 8)),  # 8 and 16 outputs: the row kernel's eight-at-a-time form
        (2, 2, (3, 16)),
    ],
)
def test_convolution_matches_dense(size, stride, channels):
    x = _input(channels[0], seed=size + 10 * stride)
    conv = ME.MinkowskiConvolution(*channels, kernel_size=size, stride=stride).double()
    out = conv(x)
    assert out.tensor_stride == (stride,) * 3
    if stride == 1:
        assert out.coordinate_key == x.coordinate_key  # submanifold: the input sites
    else:  # floor-parents of the active sites
        parents = torch.div(x.C[:, 1:], stride, rounding_mode="floor") * stride
        expected = {tuple(r) for r in torch.cat([x.C[:, :1], parents], 1).tolist()}
        assert {tuple(r) for r in out.C.tolist()} == expected
    if conv.use_mm:
        assert conv.kernel.shape == channels  # ME stores 1x1 stride-1 kernels 2-D
    else:
        assert conv.kernel.shape == (size**3, *channels)
    dense = dense_of(x, GRID, BATCH)
    reference = dense_conv(dense, conv.kernel, size, stride)
    out_grid = (GRID - 1) // stride + 1
    _check_against_dense(out, reference, out_grid, [x.F, conv.kernel])


@pytest.mark.parametrize(("c_in", "c_out"), [(1, 8), (32, 8), (64, 16), (3, 24)])
def test_eight_channel_row_kernel_gives_the_general_kernels_bits(c_in, c_out):
    """Same sums in the same order as ``convolve_rows``, so float32 results are identical, not just close."""
    from loopclosure.sparse import kernels

    rng = np.random.default_rng(c_in + c_out)
    n, volume = 300, 27
    features = rng.standard_normal((n, c_in)).astype(np.float32)
    kernel = rng.standard_normal((volume, c_in, c_out)).astype(np.float32)
    neighbors = rng.integers(-n, n, (n, volume)).astype(np.int32)
    neighbors[neighbors < 0] = -1
    general, eights = np.empty((n, c_out), np.float32), np.full((n, c_out), np.nan, np.float32)
    kernels.convolve_rows(features, kernel, neighbors, general, 0, n)
    kernels.convolve_rows_in_eights(features, kernel, neighbors, eights, 10, n)
    kernels.convolve_rows_in_eights(features, kernel, neighbors, eights, 0, 10)
    assert np.array_equal(general, eights)
    reference = np.einsum("nka,kac->nc", np.where(neighbors[..., None] >= 0, features[neighbors], 0.0), kernel)
    assert np.allclose(general, reference, atol=1e-4)


def test_dilated_and_coarse_input_match_dense():
    """Offsets scale with the input tensor stride times the dilation."""
    x = _input(3, stride=2, seed=3)
    conv = ME.MinkowskiConvolution(3, 4, kernel_size=3, dilation=2).double()
    out = conv(x)
    reference = dense_conv(dense_of(x, GRID, BATCH), conv.kernel, 3, 1, dilation=2)
    _check_against_dense(out, reference, GRID, [x.F, conv.kernel])


def test_bias_is_one_row_per_output_channel():
    x = _input(2, seed=4)
    conv = ME.MinkowskiConvolution(2, 3, kernel_size=3, bias=True).double()
    assert conv.bias.shape == (1, 3)
    reference = dense_conv(dense_of(x, GRID, BATCH), conv.kernel, 3, 1) + conv.bias.view(1, 3, 1, 1, 1)
    _check_against_dense(conv(x), reference, GRID, [x.F, conv.kernel, conv.bias])


@pytest.mark.parametrize(("size", "stride"), [(2, 2), (3, 2), (1, 2), (3, 1), (2, 1)])
def test_transposed_convolution_writes_onto_the_finer_set(size, stride):
    fine = _input(2, seed=7 + size)
    coarse_key = fine.coordinate_manager.stride(fine.coordinate_key, (stride,) * 3)
    coarse_coords = fine.coordinate_manager.coordinates(coarse_key)
    g = torch.Generator().manual_seed(size)
    features = torch.randn(len(coarse_coords), 3, generator=g, dtype=torch.float64, requires_grad=True)
    coarse = ME.SparseTensor(features, coordinate_manager=fine.coordinate_manager, coordinate_key=coarse_key)
    conv = ME.MinkowskiConvolutionTranspose(3, 4, kernel_size=size, stride=stride).double()
    out = conv(coarse)
    assert out.coordinate_key == fine.coordinate_key and torch.equal(out.C, fine.C)
    coarse_grid = (GRID - 1) // stride + 1
    reference = dense_conv_transpose(dense_of(coarse, coarse_grid, BATCH), conv.kernel, size, stride, GRID)
    _check_against_dense(out, reference, GRID, [coarse.F, conv.kernel])


def test_kernel_offset_order_first_axis_fastest():
    offsets = ME.kernel_offsets((3, 3, 3), (1, 1, 1))
    assert (
        offsets[1].tolist() == [0, -1, -1] and offsets[3].tolist() == [-1, 0, -1] and offsets[9].tolist() == [-1, -1, 0]
    )
    assert ME.kernel_offsets((2, 2, 2), (4, 4, 4)).tolist()[:3] == [[0, 0, 0], [4, 0, 0], [0, 4, 0]]


def test_kernel2_stride2_gathers_children_with_child_index():
    """Each parent receives child a at offset index a0 + 2 a1 + 4 a2 (spec A.8.5), negatives floored."""
    children = torch.tensor([[0, -1, -2, 3], [0, -2, -1, 2], [1, 5, 0, 0]], dtype=torch.int32)
    x = ME.SparseTensor(torch.eye(3, dtype=torch.float64), children)
    conv = ME.MinkowskiConvolution(3, 1, kernel_size=2, stride=2).double()
    with torch.no_grad():
        conv.kernel.copy_(torch.arange(24, dtype=torch.float64).view(8, 3, 1))
    out = conv(x)
    rows = {tuple(c): float(f) for c, f in zip(out.C.tolist(), out.F.flatten().tolist(), strict=True)}
    # child (-1,-2,3): parent (-2,-2,2), child offset (1,0,1) -> k=5; child (-2,-1,2): offset (0,1,0) -> k=2
    assert rows == {(0, -2, -2, 2): 5 * 3 + 0 + 2 * 3 + 1, (1, 4, 0, 0): 1 * 3 + 2}


def test_gradcheck_float64():
    x = _input(2, seed=11, density=0.25)
    x_small = ME.SparseTensor(x.F[:20].detach().clone().requires_grad_(), x.C[:20])
    for module in (
        ME.MinkowskiConvolution(2, 3, kernel_size=3),
        ME.MinkowskiConvolution(2, 3, kernel_size=2, stride=2, bias=True),
        ME.MinkowskiConvolution(2, 3, kernel_size=1, bias=True),
    ):
        module = module.double()
        params = [p for p in module.parameters()]

        def f(features, *weights, module=module):
            for p, w in zip(module.parameters(), weights, strict=True):
                p.data = w
            return module(x_small.replace_feature(features)).F

        assert torch.autograd.gradcheck(f, (x_small.F, *params), eps=1e-6, atol=1e-8)


def test_gradcheck_transposed():
    fine = _input(2, seed=12, density=0.25)
    key = fine.coordinate_manager.stride(fine.coordinate_key, (2, 2, 2))
    n = len(fine.coordinate_manager.coordinates(key))
    features = torch.randn(n, 2, dtype=torch.float64, requires_grad=True)
    kernel = torch.randn(8, 2, 3, dtype=torch.float64, requires_grad=True)
    kernel_map = fine.coordinate_manager.kernel_map(key, fine.coordinate_key, (2, 2, 2), (1, 1, 1), transpose=True)

    def f(feats, w):
        return ME.SparseConvolutionFunction.apply(feats, w, kernel_map)

    assert torch.autograd.gradcheck(f, (features, kernel), eps=1e-6, atol=1e-8)


def test_empty_tensor_and_single_voxel():
    empty = ME.SparseTensor(torch.zeros(0, 4, requires_grad=True), torch.zeros(0, 4, dtype=torch.int32))
    conv = ME.MinkowskiConvolution(4, 2, kernel_size=3)
    out = conv(empty)
    assert out.F.shape == (0, 2)
    out.F.sum().backward()
    assert conv.kernel.grad is not None and torch.equal(conv.kernel.grad, torch.zeros_like(conv.kernel))
    down = ME.MinkowskiConvolution(4, 2, kernel_size=2, stride=2)(empty)
    assert down.F.shape == (0, 2) and down.tensor_stride == (2, 2, 2)

    single = ME.SparseTensor(torch.randn(1, 4), torch.tensor([[0, -3, 5, -1]], dtype=torch.int32))
    out = conv(single)
    assert torch.allclose(out.F, single.F @ conv.kernel[13])  # only the centre offset (index 13) exists
    down = ME.MinkowskiConvolution(4, 2, kernel_size=2, stride=2)
    result = down(single)
    assert result.C.tolist() == [[0, -4, 4, -2]]
    assert torch.allclose(result.F, single.F @ down.kernel[1 + 2 * 1 + 4 * 1])  # child offset (1, 1, 1)


def test_kernel_maps_and_strided_sets_are_cached():
    x = _input(2, seed=13)
    manager = x.coordinate_manager
    conv_a = ME.MinkowskiConvolution(2, 2, kernel_size=3).double()
    conv_b = ME.MinkowskiConvolution(2, 2, kernel_size=3).double()
    conv_a(x)
    maps = len(manager._kernel_maps)
    conv_b(x)
    assert len(manager._kernel_maps) == maps
    down_a = ME.MinkowskiConvolution(2, 2, kernel_size=2, stride=2).double()(x)
    down_b = ME.MinkowskiConvolution(2, 2, kernel_size=2, stride=2).double()(x)
    assert down_a.coordinate_key == down_b.coordinate_key and down_a.C is down_b.C
    # the transposed map of the same layer pair is the transpose of the cached downsampling map
    up_map = manager.kernel_map(down_a.coordinate_key, x.coordinate_key, (2, 2, 2), (1, 1, 1), transpose=True)
    down_map = manager.kernel_map(x.coordinate_key, down_a.coordinate_key, (2, 2, 2), (1, 1, 1))
    assert up_map is down_map.transposed() and up_map.transposed() is down_map
    parents, children = down_map.neighbors, up_map.neighbors
    assert children.shape == (down_map.n_in, 8) and parents.shape == (down_map.n_out, 8)
    for o, k in zip(*(parents >= 0).nonzero(), strict=True):
        assert children[parents[o, k], k] == o
    assert (children >= 0).sum() == (parents >= 0).sum() == down_map.n_in  # each child has one parent


def test_negative_coordinates_floor_parents():
    x = ME.SparseTensor(
        torch.ones(3, 1), torch.tensor([[0, -1, -1, -1], [0, -3, 0, 1], [0, 1, 1, 1]], dtype=torch.int32)
    )
    out = ME.MinkowskiConvolution(1, 1, kernel_size=2, stride=2)(x)
    assert sorted(map(tuple, out.C.tolist())) == [(0, -4, 0, 0), (0, -2, -2, -2), (0, 0, 0, 0)]
    assert ORIGIN % 4 == 0


@pytest.mark.parametrize(("size", "stride"), [(3, 1), (5, 1), (2, 2)])
def test_the_per_offset_cuda_form_matches_the_cpu_tables(size, stride):
    """The GPU code path (per-offset pairs from sorted keys, gather / product / scatter per offset) run on CPU
    tensors gives the CPU kernels' results, forward and both gradients."""
    from loopclosure.sparse.conv import convolve, gather_mm_scatter, kernel_gradient
    from loopclosure.sparse.kernel_map import build_kernel_map, kernel_offsets

    x = _input(6, seed=21 + size)
    manager = x.coordinate_manager
    out_key = manager.stride(x.coordinate_key, (stride,) * 3)
    table_map = manager.kernel_map(x.coordinate_key, out_key, (size,) * 3, (1, 1, 1))
    offsets = kernel_offsets((size,) * 3, (1, 1, 1))
    out_coordinates = None if stride == 1 else manager.coordinates(out_key)
    index = manager._index(x.coordinate_key, offsets.abs().max(0).values + stride, None if stride == 1 else out_key)
    pair_map = build_kernel_map(index, out_coordinates, offsets, 1)
    assert pair_map._neighbors is None and table_map._in_maps is None  # the two forms, built independently
    assert np.array_equal(pair_map.neighbors, table_map.neighbors)
    g = torch.Generator().manual_seed(size)
    features = x.F.detach()
    kernel = torch.randn(size**3, 6, 4, generator=g, dtype=torch.float64)
    grad = torch.randn(table_map.n_out, 4, generator=g, dtype=torch.float64)
    assert torch.allclose(gather_mm_scatter(features, kernel, pair_map), convolve(features, kernel, table_map))
    assert torch.allclose(
        gather_mm_scatter(grad, kernel.transpose(1, 2), pair_map.transposed()),
        convolve(grad, kernel.transpose(1, 2), table_map.transposed()),
    )
    assert torch.allclose(
        kernel_gradient(features, grad, pair_map, kernel.shape),
        kernel_gradient(features, grad, table_map, kernel.shape),
    )


@pytest.mark.parametrize(
    ("size", "in_stride", "out_stride", "dilation"),
    [(5, 1, 1, 1), (3, 2, 2, 1), (5, 1, 1, 3), (3, 2, 4, 2), (2, 1, 2, 1), (4, 1, 1, 1)],
)
def test_neighbour_tables_match_a_dictionary_lookup(size, in_stride, out_stride, dilation):
    """Every table entry equals a brute-force lookup of the row at ``out + offset`` (dilated offsets are not
    one set stride apart, so they cannot share a cursor; even kernels have no mirror)."""
    from loopclosure.sparse.kernel_map import kernel_offsets

    x = _input(1, stride=in_stride, seed=40 + size + dilation, density=0.5)
    manager = x.coordinate_manager
    out_key = (
        manager.stride(x.coordinate_key, (out_stride // in_stride,) * 3) if out_stride > in_stride else x.coordinate_key
    )
    table = manager.kernel_map(x.coordinate_key, out_key, (size,) * 3, (dilation,) * 3).neighbors
    row_of = {tuple(r): i for i, r in enumerate(x.C.tolist())}
    offsets = kernel_offsets((size,) * 3, (in_stride * dilation,) * 3).tolist()
    expected = np.array(
        [
            [row_of.get((r[0], *(c + o for c, o in zip(r[1:], offset, strict=True))), -1) for offset in offsets]
            for r in manager.coordinates(out_key).tolist()
        ]
    )
    assert (expected >= 0).sum() > len(expected)  # neighbours found beyond the centre
    assert np.array_equal(table, expected)
