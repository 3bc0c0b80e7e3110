"""Simulator benchmark: seconds per scan per sensor, wall time of the default demo sequence, and the
realism check: KISS-ICP odometry on ``sim:town`` (HDL-64E) should drift like on real data (KITTI segment
translation error between 0.3 % and 3 %) and never diverge.

    python -m eval.bench.sim [--quick] [--json PATH]

``--quick`` times fewer scans, estimates the demo wall time from the per-scan time (marked so in the JSON:
``demo_sequence_estimated`` = 1) and runs KISS-ICP on the first 250 frames only (about 200 m).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from eval.bench.common import machine_info, print_table, save_benchmark
from odometry.base.progress import progress_bar
from odometry.datasets import open_sequence

# The town with its default HDL-64E (`loopclosure slam` without argument renders it with a VLP-16).
DEMO_URI = "sim:town"
SENSORS = ("hdl64", "vlp16", "hdl32", "os1_128")


def seconds_per_scan(sensor: str, frames: int) -> tuple[float, int]:
    """Median seconds to render one frame of the town (world built beforehand), and the rays per scan."""
    seq = open_sequence(f"sim:town?seed=1&sensor={sensor}")
    seq[0]  # builds and caches the world
    times = []
    for index in np.linspace(50, len(seq) - 1, frames).astype(int):
        start = time.perf_counter()
        seq[int(index)]
        times.append(time.perf_counter() - start)
    return float(np.median(times)), seq.sim_sensor.beams * seq.sim_sensor.columns


def kiss_icp_run(uri: str, frames: int | None) -> dict:
    """Generate the frames and run KISS-ICP (default config, max range of the sensor) on them.

    The first frame builds the world, so ``generate_s`` includes the build when nothing rendered this world
    before in the process (`main` runs this first).
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP
    from kiss_icp.metrics import sequence_error

    seq = open_sequence(uri if frames is None else f"{uri}?frames={frames}")
    config = load_config(None)
    config.data.max_range = seq.sensor.max_range
    config.data.min_range = seq.sensor.min_range
    config.mapping.voxel_size = config.data.max_range / 100.0
    odometry = KissICP(config)
    estimates, render_s, icp_s = [], 0.0, 0.0
    with progress_bar() as bar:
        task = bar.add_task(f"KISS-ICP on {seq.name}", total=len(seq), unit="frames")
        for index in range(len(seq)):
            start = time.perf_counter()
            frame = seq[index]
            render_s += time.perf_counter() - start
            start = time.perf_counter()
            odometry.register_frame(frame.points, frame.times)
            icp_s += time.perf_counter() - start
            estimates.append(odometry.last_pose.copy())
            bar.advance(task)
    gt = seq.gt_poses
    gt = np.linalg.inv(gt[0]) @ gt
    est = np.asarray(estimates)
    t_err, r_err = sequence_error(gt, est)
    deviation = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    return {
        "frames": len(seq),
        "path_m": seq.path_length(),
        "generate_s": render_s,
        "icp_s": icp_s,
        "t_err_pct": float(t_err),
        "r_err_deg_per_100m": float(r_err) * 100.0,
        "max_deviation_m": float(deviation.max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer scans, estimated demo time, 250-frame KISS-ICP")
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args()

    # First, in a process that has rendered nothing yet: its time includes building the world.
    demo = kiss_icp_run(DEMO_URI, 250 if args.quick else None)
    figures: dict[str, float] = {}
    rows = []
    for sensor in SENSORS:
        seconds, rays = seconds_per_scan(sensor, 3 if args.quick else 20)
        figures[f"s_per_scan_{sensor}"] = seconds
        rows.append((f"s_per_scan_{sensor}", seconds, f"{rays} rays"))

    full = open_sequence(DEMO_URI)
    if args.quick:
        figures["demo_sequence_s"] = demo["generate_s"] / demo["frames"] * len(full)
        figures["demo_sequence_estimated"] = 1.0
    else:
        figures["demo_sequence_s"] = demo["generate_s"]
        figures["demo_sequence_estimated"] = 0.0
    figures["demo_frames"] = float(len(full))
    figures["demo_path_m"] = float(full.path_length())
    figures["kiss_icp_segment_error_pct_town"] = demo["t_err_pct"]
    figures["kiss_icp_rotation_error_deg_per_100m_town"] = demo["r_err_deg_per_100m"]
    figures["kiss_icp_max_deviation_m_town"] = demo["max_deviation_m"]
    figures["kiss_icp_frames_town"] = float(demo["frames"])
    figures["kiss_icp_s_per_frame"] = demo["icp_s"] / demo["frames"]
    note = "estimated from the per-frame time" if args.quick else "measured"
    rows += [
        ("demo_sequence_s", figures["demo_sequence_s"], f"{len(full)} frames, {full.path_length():.0f} m, {note}"),
        ("kiss_icp_segment_error_pct_town", demo["t_err_pct"], f"on {demo['frames']} frames ({demo['path_m']:.0f} m)"),
        ("kiss_icp_rotation_error_deg_per_100m_town", demo["r_err_deg_per_100m"], ""),
        ("kiss_icp_max_deviation_m_town", demo["max_deviation_m"], "largest position error against ground truth"),
        ("kiss_icp_s_per_frame", figures["kiss_icp_s_per_frame"], ""),
    ]
    print_table("simulator", ["figure", "value", "note"], rows)
    save_benchmark(args.json, figures, machine_info())


if __name__ == "__main__":
    main()
