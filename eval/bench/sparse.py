"""Benchmark of the sparse convolution engine against spconv 2.3.8 on the same LiDAR voxels (CPU, one thread).

``python -m eval.bench.sparse [--quick] [--json PATH] [--threads N] [--voxels N]``

Input: a KITTI scan ($LOOPCLOSURE_TEST_DATA/kitti/sequences/00/velodyne/000000.bin) voxelised at 0.1 m and
cropped to the voxels nearest the sensor (25k by default), or a synthetic ray-cast scan when the data is absent.
Measured: submanifold 3x3x3 convolutions 32->32 and 64->256, forward with a cached kernel map ("warm", the
figure the targets refer to), forward with its map built ("cold"), and forward+backward, against spconv
``SubMConv3d`` with its rulebook cached / built; the kernel-map build time; the GFLOP/s achieved (2 * in * out
per existing neighbour pair) against the dense ``torch.mm`` of the same channel sizes on as many rows; and the
largest difference between our output and spconv's for the same weights.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eval.bench.common import machine_info, median_time, print_table, write_json
from loopclosure import sparse as ME
from loopclosure.progress import progress_bar

KITTI_SCAN = Path("kitti/sequences/00/velodyne/000000.bin")
VOXEL_SIZE = 0.1
CHANNELS = ((32, 32), (64, 256))


def kitti_points() -> np.ndarray | None:
    root = os.environ.get("LOOPCLOSURE_TEST_DATA")
    path = Path(root) / KITTI_SCAN if root else None
    if path is None or not path.is_file():
        return None
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]


def synthetic_points(seed: int = 0) -> np.ndarray:
    """A 64-beam scan of a flat ground and a few walls around the sensor (LiDAR-like rings and surfaces)."""
    rng = np.random.default_rng(seed)
    elevation = np.deg2rad(np.linspace(-24.8, 2.0, 64))[:, None]
    azimuth = np.deg2rad(np.linspace(0.0, 360.0, 1800, endpoint=False))[None, :]
    direction = np.stack(
        np.broadcast_arrays(
            np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)
        ),
        -1,
    )
    direction = direction.reshape(-1, 3)
    ground = np.where(direction[:, 2] < 0, -1.73 / np.minimum(direction[:, 2], -1e-6), np.inf)
    walls = np.minimum(
        np.abs(12.0 / np.where(direction[:, 0] == 0, 1e-9, direction[:, 0])),
        np.abs(8.0 / np.where(direction[:, 1] == 0, 1e-9, direction[:, 1])),
    )
    distance = np.minimum(np.minimum(ground, walls), 80.0) + rng.normal(0, 0.01, len(direction))
    return (direction * distance[:, None]).astype(np.float32)


def lidar_voxels(count: int) -> tuple[torch.Tensor, str]:
    """(count, 4) int32 rows [0, c0, c1, c2] of the voxels nearest the sensor, and where they came from."""
    points = kitti_points()
    source = "kitti 00/000000"
    if points is None:
        points, source = synthetic_points(), "synthetic ray-cast scan"
    voxels = ME.sparse_quantize(points, quantization_size=VOXEL_SIZE)
    nearest = torch.argsort((voxels.float() ** 2).sum(1), stable=True)[:count]
    return ME.batched_coordinates([voxels[nearest]]), source


@dataclass
class Case:
    name: str
    ms: float
    ratio: float | None = None


def _spconv_modules():
    """spconv with its two CPU fixes from dependency_notes.md (None when spconv is not installed)."""
    try:
        import spconv.pytorch as spconv
        import spconv.pytorch.cppcore as cppcore
        import spconv.pytorch.ops as ops
    except ImportError:
        return None
    ops.get_current_stream = cppcore.get_current_stream = lambda: 0  # CPU backward calls torch.cuda otherwise
    return spconv


def _spconv_weight(kernel: torch.Tensor) -> torch.Tensor:
    """ME (27, in, out) -> spconv (out, k0, k1, k2, in) for indices given as [b, c0, c1, c2]."""
    return ME.kernel_to_conv_weight(kernel, (3, 3, 3)).permute(0, 2, 3, 4, 1).contiguous()


def bench_channels(coordinates, c_in: int, c_out: int, repeats: int, spconv) -> tuple[dict, list]:
    g = torch.Generator().manual_seed(c_in + c_out)
    features = torch.randn(len(coordinates), c_in, generator=g)
    grad = torch.randn(len(coordinates), c_out, generator=g)
    conv = ME.MinkowskiConvolution(c_in, c_out, kernel_size=3)
    x = ME.SparseTensor(features, coordinates)
    out = conv(x)  # builds and caches the kernel map
    kernel_map = x.coordinate_manager.kernel_map(x.coordinate_key, x.coordinate_key, (3, 3, 3), (1, 1, 1))
    pairs = sum(kernel_map.pair_counts())
    tag = f"{c_in}_{c_out}"
    figures, rows = {}, []

    with torch.no_grad():
        warm = median_time(lambda: conv(x), repeats)
        cold = median_time(lambda: conv(ME.SparseTensor(features, coordinates)), repeats)
    x_grad = ME.SparseTensor(features.clone().requires_grad_(), coordinates)

    def ours_train():
        conv.zero_grad(set_to_none=True)
        x_grad.F.grad = None
        conv(x_grad).F.backward(grad)

    train = median_time(ours_train, repeats)
    dense_a = torch.randn(len(coordinates), c_in, generator=g)
    dense_w = torch.randn(c_in, c_out, generator=g)
    dense = median_time(lambda: dense_a @ dense_w, repeats)
    achieved = 2.0 * pairs * c_in * c_out / warm / 1e9
    dense_gflops = 2.0 * len(coordinates) * c_in * c_out / dense / 1e9
    figures.update(
        {
            f"ours_subm_{tag}_fwd_ms": warm * 1e3,
            f"ours_subm_{tag}_fwd_cold_ms": cold * 1e3,
            f"ours_subm_{tag}_fwd_bwd_ms": train * 1e3,
            f"gflops_subm_{tag}": achieved,
            f"dense_mm_gflops_{tag}": dense_gflops,
            f"gemm_efficiency_{tag}": achieved / dense_gflops,
            f"neighbour_pairs_{tag}": pairs,
        }
    )
    rows += [
        [f"ours subm {tag} fwd (map cached)", warm * 1e3],
        [f"ours subm {tag} fwd (map built)", cold * 1e3],
        [f"ours subm {tag} fwd+bwd", train * 1e3],
        [f"ours subm {tag} GFLOP/s vs dense mm", f"{achieved:.1f} / {dense_gflops:.1f}"],
    ]
    if spconv is None:
        return figures, rows

    spatial = coordinates[:, 1:].long()
    indices = torch.cat([coordinates[:, :1], (spatial - spatial.min(0).values).int()], 1).contiguous()
    shape = (spatial.max(0).values - spatial.min(0).values + 1).tolist()
    sp_conv = spconv.SubMConv3d(c_in, c_out, 3, bias=False, indice_key="bench")
    with torch.no_grad():
        sp_conv.weight.copy_(_spconv_weight(conv.kernel))
    sp_x = spconv.SparseConvTensor(features, indices, shape, batch_size=1)
    with torch.no_grad():
        sp_out = sp_conv(sp_x)
        difference = float((sp_out.features - out.F).abs().max())
        sp_cached = sp_out.replace_feature(features)  # carries the rulebook under indice_key "bench"
        sp_warm = median_time(lambda: sp_conv(sp_cached), repeats)
        sp_cold = median_time(lambda: sp_conv(spconv.SparseConvTensor(features, indices, shape, batch_size=1)), repeats)
    figures.update(
        {
            f"spconv_subm_{tag}_fwd_ms": sp_warm * 1e3,
            f"spconv_subm_{tag}_fwd_cold_ms": sp_cold * 1e3,
            f"ratio_subm_{tag}_fwd_vs_spconv": warm / sp_warm,
            f"ratio_subm_{tag}_fwd_cold_vs_spconv": cold / sp_cold,
            f"max_abs_diff_vs_spconv_{tag}": difference,
        }
    )
    rows += [
        [f"spconv subm {tag} fwd (rulebook cached)", sp_warm * 1e3, warm / sp_warm],
        [f"spconv subm {tag} fwd (rulebook built)", sp_cold * 1e3, cold / sp_cold],
        [f"max |ours - spconv| {tag}", difference],
    ]
    sp_features = features.clone().requires_grad_()
    sp_x_grad = spconv.SparseConvTensor(sp_features, indices, shape, batch_size=1)

    def spconv_train():
        sp_conv.zero_grad(set_to_none=True)
        sp_features.grad = None
        sp_conv(sp_x_grad).features.backward(grad)

    try:
        sp_train = median_time(spconv_train, repeats)
    except (RuntimeError, AssertionError) as error:  # report forward only where spconv's CPU backward fails
        rows.append([f"spconv subm {tag} fwd+bwd", f"failed: {error}"])
        return figures, rows
    figures.update(
        {f"spconv_subm_{tag}_fwd_bwd_ms": sp_train * 1e3, f"ratio_subm_{tag}_fwd_bwd_vs_spconv": train / sp_train}
    )
    rows.append([f"spconv subm {tag} fwd+bwd", sp_train * 1e3, train / sp_train])
    return figures, rows


def kernel_map_ms(coordinates: torch.Tensor, repeats: int) -> float:
    def build():
        manager = ME.CoordinateManager()
        key = manager.insert(coordinates, (1, 1, 1))
        manager.kernel_map(key, key, (3, 3, 3), (1, 1, 1))

    return median_time(build, repeats) * 1e3


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (under a minute)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for both engines (default 1)")
    parser.add_argument("--voxels", type=int, default=25_000, help="active voxels (default 25000)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    repeats = 5 if args.quick else 20
    coordinates, source = lidar_voxels(args.voxels)
    spconv = _spconv_modules()
    figures: dict = {"voxels": len(coordinates), "threads": args.threads}
    rows: list = []
    with progress_bar() as progress:
        task = progress.add_task("sparse bench", total=len(CHANNELS) + 1, unit="cases")
        figures["kernel_map_ms_25k"] = kernel_map_ms(coordinates, repeats)
        rows.append(["kernel map build (3x3x3, incl. sort)", figures["kernel_map_ms_25k"]])
        progress.advance(task)
        for c_in, c_out in CHANNELS:
            case_figures, case_rows = bench_channels(coordinates, c_in, c_out, repeats, spconv)
            figures.update(case_figures)
            rows += case_rows
            progress.advance(task)
    figures["gemm_efficiency_64plus"] = figures["gemm_efficiency_64_256"]
    print_table(
        f"sparse conv on {len(coordinates)} voxels of {source}, {args.threads} thread(s)",
        ["case", "ms (or value)", "ours/spconv"],
        rows,
    )
    machine = machine_info(args.threads)
    write_json(args.json, figures, machine)
    return figures


if __name__ == "__main__":
    main()
