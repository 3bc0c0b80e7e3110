"""Benchmark of the place descriptors: ms per scan and peak memory, split into preprocessing / quantisation / network.

``python -m eval.bench.descriptor [--quick] [--json PATH] [--threads N]``

Input: the real KITTI HDL-64E scan ``$LOOPCLOSURE_TEST_DATA/kitti/sequences/00/velodyne/000000.bin`` (~124k
points with reflectance): a seeded random 4,096-point subset (Oxford-sized), a 23,000-point subset (a VLP-16
scan's size, the paper's < 25 ms anchor on an RTX 3090) and the whole scan before range filtering. Without the
data, a synthetic 64-beam ray-cast scan with random intensity stands in. All go through the SI preprocessing
with the hdl64 profile. Networks are untrained (speed does not depend on the weights): full width (the
authors' 43.5 M parameters) and compact (``MinkUNeXtConfig.compact()``, quarter width).

Stages, each the median over the repeats: ``preprocess`` (range filter, spherical conversion, intensity
handling), ``quantize`` (voxels, first point), ``network`` (batched coordinates, sparse tensor, forward,
including the kernel maps, which are built per scan). ``ms_*`` is the sum of the three stage medians.

``*_network_cpu`` is the CPU time (``time.process_time``, all threads) of one more forward: on a shared machine
it is steadier than the wall time, which waits for the CPU.

``ms_120k_shipped``: the installed default weights with their own preprocessing on the whole scan, all stages.
``flop_efficiency_full_23k``: the full network's multiply-adds on the 23k scan (counted from its kernel maps,
``gmac_full_23k``) per second of its forward, over the dense GEMM rate at the same thread count (2048^3 products,
``dense_gemm_gflops``): the fastest of 7 forwards (``ms_23k_full_network_fastest``) over the fastest of 7 products,
timed in turns, so that both see the machine at the same moments. ``fixed_cost_share_full``: the full network's 4k-point
forward over its 23k-point forward, beside ``mac_share_4k_full``, the same ratio of their multiply-adds (the
coarse levels saturate, so much of the 4k time is arithmetic, not overhead), and ``overhead_share_full``, the
part of the 4k forward that its multiply-adds do not account for at the 23k forward's rate, over the 23k forward
(``fixed_cost_share_full`` cannot go below ``mac_share_4k_full`` for any engine).
``ratio_2t_vs_1t_busy_{full,shipped}``:
ms per scan at 2 threads over 1 thread while another process keeps a core busy, in an interpreter without any
``OMP_*`` / ``MKL_*`` variable.

Peak memory: ``peak_mb_23k_full`` is the growth of the peak resident set (``VmHWM``; ``ru_maxrss`` elsewhere) over one
forward pass, measured in a fresh subprocess after the model and the voxels are in memory (tracemalloc does not
see torch's allocations); ``peak_mb_23k_full_with_model`` is the growth since the interpreter started (weights,
voxels and the forward). On CUDA the figure is ``torch.cuda.max_memory_allocated`` over the forward.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from eval.bench.common import machine_info, median_time, print_table, save_benchmark, timed_beside_dense_gemm
from loopclosure.descriptor import MinkUNeXtDescriptor, load_descriptor
from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
from loopclosure.preprocess import prepare_points
from odometry.base.progress import progress_bar
from odometry.base.sensors import get_sensor

KITTI_SCAN = Path("kitti/sequences/00/velodyne/000000.bin")
SIZES = {"4k": 4096, "23k": 23000, "120k": None}  # None: the whole scan
SENSOR = "hdl64"
PAPER_ANCHOR_MS_23K = 25.0


def kitti_scan() -> tuple[np.ndarray, np.ndarray] | None:
    root = os.environ.get("LOOPCLOSURE_TEST_DATA")
    path = Path(root) / KITTI_SCAN if root else None
    if path is None or not path.is_file():
        return None
    scan = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return scan[:, :3], scan[:, 3]


def synthetic_scan(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """64 beams x 1,950 columns cast at a ground plane 1.73 m down and a ring of walls with a wavy radius."""
    rng = np.random.default_rng(seed)
    elevation = np.radians(np.linspace(-24.8, 2.0, 64))[:, None]
    azimuth = np.radians(np.linspace(0.0, 360.0, 1950, endpoint=False))[None, :]
    horizontal = np.cos(elevation)
    down = np.sin(elevation)
    ground = np.where(down < 0, -1.73 / np.minimum(down, -1e-6), np.inf) * np.ones_like(azimuth)
    wall = (15.0 + 8.0 * np.sin(3 * azimuth)) / horizontal * np.ones_like(elevation)
    distance = np.minimum(ground, wall) + rng.normal(0, 0.02, ground.shape)
    directions = np.stack(np.broadcast_arrays(horizontal * np.cos(azimuth), horizontal * np.sin(azimuth), down), -1)
    points = (directions * distance[..., None]).reshape(-1, 3)
    return points.astype(np.float32), rng.random(len(points)).astype(np.float32)


def subsets(points: np.ndarray, intensity: np.ndarray, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = {}
    for name, size in SIZES.items():
        index = np.arange(len(points)) if size is None else np.sort(rng.choice(len(points), size, replace=False))
        out[name] = (points[index], intensity[index])
    return out


def untrained(config: MinkUNeXtConfig, device: str) -> MinkUNeXtDescriptor:
    return load_descriptor(
        "minkunext-si", device=device, sensor=SENSOR, weights=None, random_init=True, seed=0, model_config=config
    )


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_stages(desc: MinkUNeXtDescriptor, scan, repeats: int, warmup: int) -> dict[str, float]:
    """Median seconds of each stage on one scan."""
    sensor = get_sensor(SENSOR)
    config = desc.preprocess
    prepared = prepare_points(*scan, sensor, config)
    voxels = config.voxelize(prepared, sensor)

    def network():
        desc.embed([voxels])
        synchronize(desc.device)

    cpu_start = time.process_time()
    network()
    network_cpu = time.process_time() - cpu_start
    return {
        "network_cpu": network_cpu,
        "preprocess": median_time(lambda: prepare_points(*scan, sensor, config), repeats, warmup),
        "quantize": median_time(lambda: config.voxelize(prepared, sensor), repeats, warmup),
        "network": median_time(network, repeats, warmup),
        "points": len(scan[0]),
        "voxels": len(voxels.coordinates),
    }


def network_macs(desc: MinkUNeXtDescriptor, voxels) -> int:
    """Multiply-adds of one forward, counted from the kernel maps (pairs x in x out per convolution; rows x in
    x out for 1x1 products)."""
    from loopclosure import sparse as ME

    total = 0

    def count(module, inputs, output) -> None:
        nonlocal total
        x = inputs[0]
        if module.use_mm:
            pairs = x.F.shape[0]
        else:
            maps = x.coordinate_manager
            kernel_map = maps.kernel_map(
                x.coordinate_key, output.coordinate_key, module.kernel_size, module.dilation, module.is_transpose
            )
            pairs = kernel_map.pair_count
        total += pairs * module.in_channels * module.out_channels

    convolutions = [
        m for m in desc.model.modules() if isinstance(m, ME.MinkowskiConvolution | ME.MinkowskiConvolutionTranspose)
    ]
    hooks = [m.register_forward_hook(count) for m in convolutions]
    try:
        desc.embed(voxels)
    finally:
        for hook in hooks:
            hook.remove()
    return total


def peak_memory_mb(size: str, width: float, device: str, threads: int) -> dict[str, float]:
    """Run ``_measure_memory`` in a fresh interpreter, so that earlier runs do not hold the peak."""
    command = [sys.executable, "-m", "eval.bench.descriptor", "--memory-probe", f"{size},{width},{device},{threads}"]
    result = subprocess.run(command, capture_output=True, text=True, check=True, env=os.environ.copy())
    return json.loads(result.stdout.strip().splitlines()[-1])


def peak_rss_kib() -> int:
    """The process's resident-set high-water mark. ``VmHWM`` belongs to this address space; ``ru_maxrss`` would
    carry the parent's peak across fork + exec on Linux, hiding the child's."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _measure_memory(spec: str) -> None:
    size, width, device, threads = spec.split(",")
    torch.set_num_threads(int(threads))
    points, intensity = kitti_scan() or synthetic_scan()
    scan = subsets(points, intensity)[size]
    start = peak_rss_kib()
    # No init pass: its temporaries would set a high-water mark above the forward's (the engine's constructors
    # already fill the kernels in place).
    model = MinkUNeXt(MinkUNeXtConfig(width=float(width)), initialize=False)
    desc = MinkUNeXtDescriptor(model, sensor=SENSOR, device=device)
    voxels = desc.voxelize([scan])
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        desc.embed(voxels)
        forward = (torch.cuda.max_memory_allocated() - base) / 2**20
        total = torch.cuda.max_memory_allocated() / 2**20
    else:
        before = peak_rss_kib()
        desc.embed(voxels)
        after = peak_rss_kib()
        forward, total = (after - before) / 1024, (after - start) / 1024
    print(json.dumps({"forward_mb": forward, "total_mb": total}))


BUSY_LOOP = "while True: pass"


def threads_beside_busy(model: str, repeats: int) -> dict[str, float]:
    """Median ms per scan of ``model`` ("full" or "shipped") at 1 and at 2 threads while another process keeps
    one core busy, measured in a fresh interpreter whose environment has no ``OMP_*`` / ``MKL_*`` variable
    (the library alone decides how it uses threads)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMP_", "MKL_"))}
    busy = subprocess.Popen([sys.executable, "-c", BUSY_LOOP])
    try:
        command = [sys.executable, "-m", "eval.bench.descriptor", "--threads-probe", f"{model},{repeats}"]
        result = subprocess.run(command, capture_output=True, text=True, check=True, env=env)
    finally:
        busy.kill()
        busy.wait()
    return json.loads(result.stdout.strip().splitlines()[-1])


def _measure_threads(spec: str) -> None:
    model, repeats = spec.split(",")
    points, intensity = kitti_scan() or synthetic_scan()
    if model == "full":
        desc, scan = untrained(MinkUNeXtConfig(), "cpu"), subsets(points, intensity)["23k"]
    else:
        desc, scan = load_descriptor("minkunext-si", sensor=SENSOR), (points, intensity)
    times: dict[int, list[float]] = {1: [], 2: []}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        desc.describe(*scan)
    for _ in range(int(repeats)):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            start = time.perf_counter()
            desc.describe(*scan)
            times[threads].append(time.perf_counter() - start)
    one, two = (float(np.median(times[t])) * 1e3 for t in (1, 2))
    print(
        json.dumps({f"ms_busy_1t_{model}": one, f"ms_busy_2t_{model}": two, f"ratio_2t_vs_1t_busy_{model}": two / one})
    )


def scancontext_ms(scan, repeats: int) -> tuple[float, float]:
    sc = load_descriptor("scancontext", lidar_height=1.73)
    desc = sc.describe(scan[0])
    other = np.roll(desc.reshape(20, 60), 7, axis=1).reshape(-1)
    describe = median_time(lambda: sc.describe(scan[0]), repeats, 1) * 1e3
    distance = median_time(lambda: sc.distance(desc, other), repeats, 1) * 1e3
    return describe, distance


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f}"


def run(quick: bool, threads: int) -> tuple[dict, list, str]:
    torch.set_num_threads(threads)
    data = kitti_scan()
    source = "KITTI 00/000000" if data is not None else "synthetic 64-beam scan"
    scans = subsets(*(data or synthetic_scan()))
    repeats, warmup = (1, 0) if quick else (5, 1)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    cases = [(size, "full", MinkUNeXtConfig()) for size in SIZES] + [("23k", "compact", MinkUNeXtConfig.compact())]
    if not quick:
        cases += [("4k", "compact", MinkUNeXtConfig.compact()), ("120k", "compact", MinkUNeXtConfig.compact())]
    figures, rows = {}, []
    with progress_bar() as bar:
        task = bar.add_task("descriptor bench", total=len(cases) * len(devices) + 3, unit="cases")
        models: dict[tuple[str, str], MinkUNeXtDescriptor] = {}
        for device in devices:
            for size, label, config in cases:
                key = (label, device)
                if key not in models:
                    models[key] = untrained(config, device)
                stages = time_stages(models[key], scans[size], repeats, warmup)
                total = stages["preprocess"] + stages["quantize"] + stages["network"]
                suffix = "" if device == "cpu" else "_cuda"
                name = f"ms_{size}_{label}{suffix}"
                figures[name] = total * 1e3
                for stage in ("preprocess", "quantize", "network", "network_cpu"):
                    figures[f"{name}_{stage}"] = stages[stage] * 1e3
                figures[f"voxels_{size}"] = stages["voxels"]
                rows.append(
                    [f"{size} {label}", device, stages["points"], stages["voxels"]]
                    + [ms(stages[s]) for s in ("preprocess", "quantize", "network", "network_cpu")]
                    + [ms(total)]
                )
                bar.advance(task)
        for device in devices:
            suffix = "" if device == "cpu" else "_cuda"
            memory = peak_memory_mb("23k", 1.0, device, threads)
            figures[f"peak_mb_23k_full{suffix}"] = memory["forward_mb"]
            figures[f"peak_mb_23k_full_with_model{suffix}"] = memory["total_mb"]
        bar.advance(task)
        shipped = load_descriptor("minkunext-si", sensor=SENSOR)  # the installed weights and their preprocessing
        stages = time_stages(shipped, scans["120k"], max(repeats, 3), max(warmup, 1))
        shipped_ms = stages["preprocess"] + stages["quantize"] + stages["network"]
        figures["ms_120k_shipped"] = shipped_ms * 1e3
        for stage in ("preprocess", "quantize", "network", "network_cpu"):
            figures[f"ms_120k_shipped_{stage}"] = stages[stage] * 1e3
        rows.append(
            ["120k shipped", "cpu", stages["points"], stages["voxels"]]
            + [ms(stages[s]) for s in ("preprocess", "quantize", "network", "network_cpu")]
            + [ms(shipped_ms)]
        )
        full = models[("full", "cpu")]
        voxels = full.voxelize([scans["23k"]])
        macs = network_macs(full, voxels)
        forward = {"forward": lambda: full.embed(voxels)}
        best, dense = timed_beside_dense_gemm(forward, threads, repeats=3 if quick else 7)
        figures["gmac_full_23k"] = macs / 1e9
        figures["dense_gemm_gflops"] = dense.wall_gflops
        figures["ms_23k_full_network_fastest"] = best["forward"] * 1e3
        figures["flop_efficiency_full_23k"] = 2.0 * macs / best["forward"] / 1e9 / dense.wall_gflops
        figures["fixed_cost_share_full"] = figures["ms_4k_full_network"] / figures["ms_23k_full_network"]
        # The deep levels hold about as many voxels for 4k points as for 23k: this share of the time is arithmetic.
        figures["mac_share_4k_full"] = network_macs(full, full.voxelize([scans["4k"]])) / macs
        figures["overhead_share_full"] = (
            figures["ms_4k_full_network"] - figures["mac_share_4k_full"] * figures["ms_23k_full_network"]
        ) / figures["ms_23k_full_network"]
        bar.advance(task)
        for model in ("full", "shipped"):
            figures.update(threads_beside_busy(model, 3 if quick else 7))
        describe, distance = scancontext_ms(scans["23k"], 3 if quick else 20)
        figures["ms_23k_scancontext"] = describe
        figures["ms_scancontext_distance"] = distance
        bar.advance(task)
    figures["params_full"] = sum(p.numel() for p in MinkUNeXt(initialize=False).parameters())
    figures["params_compact"] = sum(
        p.numel() for p in MinkUNeXt(MinkUNeXtConfig.compact(), initialize=False).parameters()
    )
    rows.append(["23k scancontext", "cpu", len(scans["23k"][0]), "-", "-", "-", "-", "-", ms(describe / 1e3)])
    return figures, rows, source


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one timed run per case, fewer cases")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch intra-op threads")
    parser.add_argument("--memory-probe", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--threads-probe", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads_probe:
        _measure_threads(args.threads_probe)
        return
    if args.memory_probe:
        _measure_memory(args.memory_probe)
        return
    figures, rows, source = run(args.quick, args.threads)
    headers = ["case", "dev", "points", "voxels", "prep ms", "quant ms", "net ms", "net cpu ms", "total ms"]
    print_table(f"Descriptor timing ({source}, untrained weights)", headers, rows)
    print(
        f"peak memory of a full-width forward on 23k points: {figures['peak_mb_23k_full']:.0f} MB (CPU RSS growth, "
        f"{figures['peak_mb_23k_full_with_model']:.0f} MB with the weights); "
        f"paper anchor: < {PAPER_ANCHOR_MS_23K:.0f} ms for 23k points on an RTX 3090"
    )
    print(
        f"full network, {args.threads} thread(s): {figures['gmac_full_23k']:.1f} GMAC on 23k points at "
        f"{figures['flop_efficiency_full_23k']:.3f} of the dense GEMM rate "
        f"({figures['dense_gemm_gflops']:.0f} GFLOP/s); "
        f"4k / 23k time {figures['fixed_cost_share_full']:.3f} for {figures['mac_share_4k_full']:.3f} of the "
        f"multiply-adds, overhead {figures['overhead_share_full']:.3f}; 2 / 1 threads beside a busy process "
        f"{figures['ratio_2t_vs_1t_busy_full']:.3f} (full), {figures['ratio_2t_vs_1t_busy_shipped']:.3f} (shipped)"
    )
    save_benchmark(args.json, figures, machine_info(args.threads))


if __name__ == "__main__":
    main()
