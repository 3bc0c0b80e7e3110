"""Benchmark of the sparse convolution engine against spconv 2.3.8 on the same LiDAR voxels (CPU, one thread).

``python -m eval.bench.sparse [--quick] [--json PATH] [--threads N] [--voxels N]``

Input: a KITTI scan ($LOOPCLOSURE_TEST_DATA/kitti/sequences/00/velodyne/000000.bin) voxelised at 0.1 m and
cropped to the voxels nearest the sensor (25k by default, kept in scan order), or a synthetic ray-cast scan
when the data is absent. Measured, with every engine timed in turns (interleaved) and the median taken:
submanifold 3x3x3 convolutions 32->32 and 64->256, forward with a cached kernel map (the figure the targets
refer to) and with the map built, and forward+backward, against spconv ``SubMConv3d`` with its rulebook
cached / built; the same forward with one im2col GEMM instead of per-offset products; the kernel-map build;
the GFLOP/s achieved (2 * in * out per existing neighbour pair) against the machine's dense GEMM rate (2048^3
products at the same thread count, ``dense_gemm_gflops``), so ``gemm_efficiency_*`` cannot pass 1 by a badly shaped
reference; and the largest difference between our output and spconv's for the same weights.

Figures are CPU time of this process (``*_ms``; ratios from them): on a machine shared with other work that is
the steadier measure of single-threaded compute. Wall-clock medians are printed and kept as ``*_wall_ms``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from eval.bench.common import (
    GemmRate,
    Timing,
    dense_gemm_rate,
    interleaved_times,
    machine_info,
    print_table,
    save_benchmark,
)
from loopclosure import sparse as ME
from odometry.base.progress import progress_bar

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
    return ME.batched_coordinates([voxels[nearest.sort().values]]), source  # in scan order, as quantised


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


def im2col_forward(features: torch.Tensor, kernel: torch.Tensor, kernel_map: ME.KernelMap) -> torch.Tensor:
    """The alternative GEMM layout: neighbours gathered into (N, kv * in) columns, then one matmul."""
    columns = features.new_zeros(kernel_map.n_out, kernel.shape[0], features.shape[1])
    for k in range(kernel.shape[0]):
        if k == kernel_map.identity:
            columns[:, k] = features
        elif kernel_map.in_maps[k].numel():
            columns[kernel_map.out_maps[k], k] = features[kernel_map.in_maps[k]]
    return columns.view(kernel_map.n_out, -1) @ kernel.reshape(-1, kernel.shape[2])


class _SpconvCase:
    """spconv's SubMConv3d on the same voxels and weights."""

    def __init__(self, spconv, coordinates, features, kernel, c_in, c_out):
        self.spconv = spconv
        spatial = coordinates[:, 1:].long()
        self.indices = torch.cat([coordinates[:, :1], (spatial - spatial.min(0).values).int()], 1).contiguous()
        self.shape = (spatial.max(0).values - spatial.min(0).values + 1).tolist()
        self.conv = spconv.SubMConv3d(c_in, c_out, 3, bias=False, indice_key="bench")
        with torch.no_grad():
            self.conv.weight.copy_(_spconv_weight(kernel))
        self.features = features
        with torch.no_grad():
            self.output = self.conv(self.fresh())
        self.cached = self.output.replace_feature(features)  # carries the rulebook under indice_key "bench"
        self.train_features = features.clone().requires_grad_()
        self.train_input = self.cached.replace_feature(self.train_features)

    def fresh(self):
        return self.spconv.SparseConvTensor(self.features, self.indices, self.shape, batch_size=1)

    def train(self, grad):
        self.conv.zero_grad(set_to_none=True)
        self.train_features.grad = None
        self.conv(self.train_input).features.backward(grad)


def bench_channels(coordinates, c_in: int, c_out: int, repeats: int, spconv, dense: GemmRate) -> tuple[dict, list]:
    g = torch.Generator().manual_seed(c_in + c_out)
    features = torch.randn(len(coordinates), c_in, generator=g)
    grad = torch.randn(len(coordinates), c_out, generator=g)
    conv = ME.MinkowskiConvolution(c_in, c_out, kernel_size=3)
    x = ME.SparseTensor(features, coordinates)
    out = conv(x)  # builds and caches the kernel map
    kernel_map = x.coordinate_manager.kernel_map(x.coordinate_key, x.coordinate_key, (3, 3, 3), (1, 1, 1))
    pairs = sum(kernel_map.pair_counts())
    x_train = ME.SparseTensor(
        features.clone().requires_grad_(), coordinate_manager=x.coordinate_manager, coordinate_key=x.coordinate_key
    )

    def ours_train():
        conv.zero_grad(set_to_none=True)
        x_train.F.grad = None
        conv(x_train).F.backward(grad)

    forward = {
        "ours": lambda: conv(x),
        "ours_cold": lambda: conv(ME.SparseTensor(features, coordinates)),
        "ours_im2col": lambda: im2col_forward(features, conv.kernel, kernel_map),
    }
    sp = None if spconv is None else _SpconvCase(spconv, coordinates, features, conv.kernel, c_in, c_out)
    if sp is not None:
        forward["spconv"] = lambda: sp.conv(sp.cached)
        forward["spconv_cold"] = lambda: sp.conv(sp.fresh())
    with torch.no_grad():
        times = interleaved_times(forward, repeats)
    train = {"ours": ours_train}
    spconv_backward_error = None
    if sp is not None:
        try:
            sp.train(grad)
            train["spconv"] = lambda: sp.train(grad)
        except (RuntimeError, AssertionError) as error:  # report forward only where spconv's CPU backward fails
            spconv_backward_error = str(error)
    train_times = interleaved_times(train, max(3, repeats // 2))

    tag = f"{c_in}_{c_out}"
    ours = times["ours"]
    achieved = 2.0 * pairs * c_in * c_out / ours.cpu_s / 1e9
    dense_gflops = dense.cpu_gflops
    figures = {
        f"neighbour_pairs_{tag}": pairs,
        f"ours_subm_{tag}_fwd_ms": ours.cpu_s * 1e3,
        f"ours_subm_{tag}_fwd_wall_ms": ours.wall_s * 1e3,
        f"ours_subm_{tag}_fwd_cold_ms": times["ours_cold"].cpu_s * 1e3,
        f"ours_subm_{tag}_fwd_im2col_ms": times["ours_im2col"].cpu_s * 1e3,
        f"ours_subm_{tag}_fwd_bwd_ms": train_times["ours"].cpu_s * 1e3,
        f"gflops_subm_{tag}": achieved,
        f"gemm_efficiency_{tag}": achieved / dense_gflops,
    }
    rows = [
        [f"{tag} ours fwd, map cached", ours.cpu_s * 1e3, ours.wall_s * 1e3, ""],
        [f"{tag} ours fwd, map built", times["ours_cold"].cpu_s * 1e3, times["ours_cold"].wall_s * 1e3, ""],
        [f"{tag} ours fwd, im2col GEMM", times["ours_im2col"].cpu_s * 1e3, times["ours_im2col"].wall_s * 1e3, ""],
        [f"{tag} ours fwd+bwd", train_times["ours"].cpu_s * 1e3, train_times["ours"].wall_s * 1e3, ""],
        [
            f"{tag} GFLOP/s ours / dense GEMM",
            f"{achieved:.1f} / {dense_gflops:.1f}",
            "",
            f"eff {achieved / dense_gflops:.2f}",
        ],
    ]
    if sp is None:
        return figures, rows
    warm, cold = times["spconv"], times["spconv_cold"]
    difference = float((sp.output.features - out.F).abs().max())
    figures.update(
        {
            f"spconv_subm_{tag}_fwd_ms": warm.cpu_s * 1e3,
            f"spconv_subm_{tag}_fwd_cold_ms": cold.cpu_s * 1e3,
            f"ratio_subm_{tag}_fwd_vs_spconv": ours.cpu_s / warm.cpu_s,
            f"ratio_subm_{tag}_fwd_vs_spconv_wall": ours.wall_s / warm.wall_s,
            f"ratio_subm_{tag}_fwd_cold_vs_spconv": times["ours_cold"].cpu_s / cold.cpu_s,
            f"max_abs_diff_vs_spconv_{tag}": difference,
        }
    )
    rows += [
        [f"{tag} spconv fwd, rulebook cached", warm.cpu_s * 1e3, warm.wall_s * 1e3, f"{ours.cpu_s / warm.cpu_s:.3f}"],
        [
            f"{tag} spconv fwd, rulebook built",
            cold.cpu_s * 1e3,
            cold.wall_s * 1e3,
            f"{times['ours_cold'].cpu_s / cold.cpu_s:.3f}",
        ],
        [f"{tag} max |ours - spconv|", f"{difference:.2e}", "", ""],
    ]
    if spconv_backward_error is not None:
        rows.append([f"{tag} spconv fwd+bwd", f"failed: {spconv_backward_error}", "", ""])
        return figures, rows
    sp_train = train_times["spconv"]
    figures.update(
        {
            f"spconv_subm_{tag}_fwd_bwd_ms": sp_train.cpu_s * 1e3,
            f"ratio_subm_{tag}_fwd_bwd_vs_spconv": train_times["ours"].cpu_s / sp_train.cpu_s,
        }
    )
    rows.append(
        [
            f"{tag} spconv fwd+bwd",
            sp_train.cpu_s * 1e3,
            sp_train.wall_s * 1e3,
            f"{train_times['ours'].cpu_s / sp_train.cpu_s:.3f}",
        ]
    )
    return figures, rows


def kernel_map_times(coordinates: torch.Tensor, repeats: int, spconv) -> dict[str, Timing]:
    """Our coordinate insert + 3x3x3 submanifold kernel map, and spconv's submanifold rulebook."""

    def ours():
        manager = ME.CoordinateManager()
        key = manager.insert(coordinates, (1, 1, 1))
        manager.kernel_map(key, key, (3, 3, 3), (1, 1, 1))

    fns = {"ours": ours}
    if spconv is not None:
        sp = _SpconvCase(spconv, coordinates, torch.zeros(len(coordinates), 1), torch.zeros(27, 1, 1), 1, 1)
        fns["spconv"] = lambda: sp.conv(sp.fresh())  # 1 -> 1 channels: the rulebook dominates
    with torch.no_grad():
        return interleaved_times(fns, repeats)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (under a minute)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for both engines (default 1)")
    parser.add_argument("--voxels", type=int, default=25_000, help="active voxels (default 25000)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    repeats = 5 if args.quick else 21
    coordinates, source = lidar_voxels(args.voxels)
    spconv = _spconv_modules()
    figures: dict = {"voxels": len(coordinates), "threads": args.threads}
    dense = dense_gemm_rate(args.threads)
    figures["dense_gemm_gflops"] = dense.cpu_gflops
    figures["dense_gemm_gflops_wall"] = dense.wall_gflops
    with progress_bar() as progress:
        task = progress.add_task("sparse bench", total=len(CHANNELS) + 1, unit="cases")
        maps = kernel_map_times(coordinates, repeats, spconv)
        figures["kernel_map_ms_25k"] = maps["ours"].cpu_s * 1e3
        figures["kernel_map_wall_ms_25k"] = maps["ours"].wall_s * 1e3
        rows = [["kernel map 3x3x3 (insert + sort + pairs)", maps["ours"].cpu_s * 1e3, maps["ours"].wall_s * 1e3, ""]]
        if "spconv" in maps:
            figures["spconv_rulebook_1ch_fwd_ms"] = maps["spconv"].cpu_s * 1e3
            rows.append(
                [
                    "spconv 1->1 ch fwd incl. rulebook",
                    maps["spconv"].cpu_s * 1e3,
                    maps["spconv"].wall_s * 1e3,
                    f"{maps['ours'].cpu_s / maps['spconv'].cpu_s:.3f}",
                ]
            )
        progress.advance(task)
        for c_in, c_out in CHANNELS:
            case_figures, case_rows = bench_channels(coordinates, c_in, c_out, repeats, spconv, dense)
            figures.update(case_figures)
            rows += case_rows
            progress.advance(task)
    figures["gemm_efficiency_64plus"] = figures["gemm_efficiency_64_256"]
    print_table(
        f"sparse conv, {len(coordinates)} voxels of {source}, {args.threads} thread(s); medians of interleaved runs",
        ["case", "CPU ms (or value)", "wall ms", "ours/spconv (CPU)"],
        rows,
    )
    save_benchmark(args.json, figures, machine_info(args.threads))
    return figures


if __name__ == "__main__":
    main()
