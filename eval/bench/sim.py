"""Simulator benchmark: seconds per scan per sensor, wall time of the default demo sequence, and the
realism checks: plain KISS-ICP (default config) should drift on simulated drives as it does on real data,
and never diverge.

    python -m eval.bench.sim [--quick] [--json PATH] [--data DIR] [--routes 00,08] [--frames N] [--start K]
                             [--plot PNG]

- ``sim:town`` (HDL-64E, motion-distorted scans with per-point times): KITTI segment translation error
  between 0.3 % and 3 %.
- KITTI's real routes (``sim:trajectory`` on ``DIR/kitti_gt_poses/RR.txt``, HDL-64E): position error after
  80 frames under 1 m (``kiss_icp_error_80_m_RR``) and a segment error between 0.3 % and 1.5 %
  (``kiss_icp_segment_error_pct_RR``; real KITTI: 0.49 % on average), with the worst 100 m segment as the
  sign of a divergence (``kiss_icp_worst_100m_pct_RR``). The scans are rendered deskewed and read as
  KISS-ICP's KITTI reader reads KITTI's odometry scans, which gave the 0.49 %: without per-point times,
  with its default 100 m range, and with its vertical correction (``KITTI_VERTICAL_CORRECTION_DEG``, which
  takes out most of the simulated HDL-64E's 0.22 deg elevation bias as it does KITTI's; without it the bent
  ground adds a height drift the real figures do not have). The routes keep the returns KITTI's recordings
  keep (up to 80 m, `odometry.sim.sensors.RECORDED_UNITS`). ``DIR`` defaults to
  ``$LOOPCLOSURE_TEST_DATA``; without it the routes are skipped.
- The same estimate scored as KITTI scores real odometry, against the trajectory file itself
  (``kiss_icp_segment_error_vs_file_pct_RR``), and the file against the simulator's ground truth
  (``ground_truth_height_error_pct_RR``). The simulator drives a road consistent with the file's
  orientations (`odometry.sim.ground`); the file's GPS heights are not, and a real odometry scored against
  them carries their error: the real 0.49 % includes it, the simulated ground truth does not.

``--quick`` times fewer scans, estimates the demo wall time from the per-scan time (marked so in the JSON:
``demo_sequence_estimated`` = 1), runs KISS-ICP on the first 250 frames of the town and on the first
`QUICK_ROUTE_FRAMES` of each route (too short for a segment error on most routes: NaN there). A route's
window is otherwise the whole route, or ``--frames N`` from pose ``--start K`` (``kiss_icp_frames_RR``,
``kiss_icp_start_RR`` and ``kiss_icp_path_m_RR`` say which window gave the figures): the segment error
needs windows longer than 100 m, and KITTI's segments run to 800 m.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from eval.bench.common import machine_info, print_table, save_benchmark
from odometry.base.geometry import interpolate_poses
from odometry.base.progress import progress_bar
from odometry.base.trajectory_metrics import kitti_segment_error, kitti_segments
from odometry.datasets import open_sequence
from odometry.datasets.kitti import correct_kitti_scan
from odometry.sim.trajectory import load_poses

# The town with its default HDL-64E (`loopclosure slam` without argument renders it with a VLP-16).
DEMO_URI = "sim:town"
SENSORS = ("hdl64", "vlp16", "hdl32", "os1_128")
ROUTES = tuple(f"{k:02d}" for k in range(11))
ROUTE_URI = "sim:trajectory?poses={poses}&sensor=hdl64&deskewed=1"
QUICK_ROUTE_FRAMES = 80
ERROR_AFTER_FRAMES = 80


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


def kiss_icp_run(
    uri: str, frames: int | None, label: str, kitti_correction: bool = False, poses_file: Path | None = None
) -> dict:
    """Generate the frames and run KISS-ICP (default config) on them; its errors against the ground truth.
    ``kitti_correction`` reads each scan as KISS-ICP reads KITTI's: raised by its vertical correction, with the
    default config's 100 m range (and 1 m voxels), which gave its 0.49 %; otherwise the range is the sensor's.
    With the ``poses_file`` a ``sim:trajectory`` URI drives along, also its errors against that file's own poses.

    The first frame builds the world, so ``generate_s`` and ``world_s`` include the build when nothing
    rendered this world before in the process (`main` runs the town first; each route is a world of its own).
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    start = time.perf_counter()
    seq = open_sequence(uri if frames is None else f"{uri}{'&' if '?' in uri else '?'}frames={frames}")
    config = load_config(None)
    if not kitti_correction:
        config.data.max_range = seq.sensor.max_range
        config.data.min_range = seq.sensor.min_range
    config.mapping.voxel_size = config.data.max_range / 100.0
    odometry = KissICP(config)
    estimates, icp_s, first_frame_s = [], 0.0, 0.0
    with progress_bar() as bar:
        task = bar.add_task(f"KISS-ICP on {label}", total=len(seq), unit="frames")
        for index in range(len(seq)):
            frame = seq[index]
            tick = time.perf_counter()
            if index == 0:
                first_frame_s = tick - start  # opening the sequence and building its world
            points = correct_kitti_scan(frame.points) if kitti_correction else frame.points
            odometry.register_frame(points, np.array([]) if frame.times is None else frame.times)
            icp_s += time.perf_counter() - tick
            estimates.append(odometry.last_pose.copy())
            bar.advance(task)
    generate_s = time.perf_counter() - start - icp_s
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    est = np.asarray(estimates)
    segments = kitti_segment_error(gt, est)
    hundred = kitti_segments(gt, est, lengths=(100.0,))
    deviation = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    vs_file = {}
    if poses_file is not None:
        recorded = recorded_poses(seq, poses_file)
        vs_file = {
            "t_err_vs_file_pct": kitti_segment_error(recorded, est)["t_pct"],
            "file_vs_gt_pct": kitti_segment_error(gt, recorded)["t_pct"],
        }
    return {
        **vs_file,
        "frames": len(seq),
        "path_m": seq.path_length(),
        "generate_s": generate_s,
        "world_s": first_frame_s,
        "render_s_per_frame": (generate_s - first_frame_s) / max(len(seq) - 1, 1),
        "icp_s": icp_s,
        "t_err_pct": segments["t_pct"],
        "r_err_deg_per_100m": segments["r_deg_per_100m"],
        "worst_100m_pct": float(hundred[:, 2].max() * 100.0) if len(hundred) else float("nan"),
        "max_deviation_m": float(deviation.max()),
        "error_80_m": float(deviation[ERROR_AFTER_FRAMES - 1]) if len(seq) >= ERROR_AFTER_FRAMES else float("nan"),
        "estimates": est,
        "ground_truth": gt,
    }


def recorded_poses(seq, poses_file: Path) -> np.ndarray:
    """The trajectory file's own poses (heights as recorded) at the frames of a ``sim:trajectory`` sequence,
    relative to the first frame: what the simulated ground truth would be without its road fit."""
    stamps, poses = load_poses(str(poses_file), seq.options.format, seq.options.frame, seq.options.mount)
    recorded = interpolate_poses(stamps - stamps[seq.options.start], poses, seq.stamps)
    return np.linalg.inv(recorded[0]) @ recorded


def route_figures(
    data: Path, routes: tuple[str, ...], frames: int | None, start: int = 0
) -> tuple[dict[str, float], list[tuple], dict]:
    """Figures and table rows of KISS-ICP on each route (``frames`` from pose ``start``; None: to the route's
    end), and the runs themselves (for the plot)."""
    figures: dict[str, float] = {}
    rows = []
    runs = {}
    for route in routes:
        poses = data / "kitti_gt_poses" / f"{route}.txt"
        uri = ROUTE_URI.format(poses=poses) + (f"&start={start}" if start else "")
        run = kiss_icp_run(uri, frames, f"route {route}", kitti_correction=True, poses_file=poses)
        runs[route] = run
        for name, key in (
            ("error_80_m", "error_80_m"),
            ("segment_error_pct", "t_err_pct"),
            ("segment_error_vs_file_pct", "t_err_vs_file_pct"),
            ("rotation_error_deg_per_100m", "r_err_deg_per_100m"),
            ("worst_100m_pct", "worst_100m_pct"),
            ("max_deviation_m", "max_deviation_m"),
            ("frames", "frames"),
            ("path_m", "path_m"),
        ):
            figures[f"kiss_icp_{name}_{route}"] = float(run[key])
        figures[f"ground_truth_height_error_pct_{route}"] = float(run["file_vs_gt_pct"])
        figures[f"kiss_icp_start_{route}"] = float(start)
        figures[f"sim_world_s_{route}"] = run["world_s"]
        figures[f"sim_s_per_frame_{route}"] = run["render_s_per_frame"]
        rows.append(
            (
                f"route {route}",
                run["error_80_m"],
                run["t_err_pct"],
                run["t_err_vs_file_pct"],
                run["worst_100m_pct"],
                run["max_deviation_m"],
                f"{run['frames']} frames from {start}, {run['path_m']:.0f} m; world {run['world_s']:.0f} s, "
                f"{run['render_s_per_frame']:.3f} s/frame",
            )
        )
    return figures, rows, runs


def plot_routes(runs: dict, path: str) -> None:
    """Ground truth and KISS-ICP from above, one panel per route, with its figures in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(len(runs), 4)
    rows = int(np.ceil(len(runs) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 4.2 * rows), dpi=100, squeeze=False)
    for ax in axes.ravel()[len(runs) :]:
        ax.axis("off")
    for ax, (route, run) in zip(axes.ravel(), runs.items(), strict=False):
        gt, est = run["ground_truth"][:, :2, 3], run["estimates"][:, :2, 3]
        ax.plot(gt[:, 0], gt[:, 1], color="#455a64", lw=1.2, label="ground truth")
        ax.plot(est[:, 0], est[:, 1], color="#e65100", lw=0.9, label="KISS-ICP")
        ax.set_aspect("equal", adjustable="datalim")
        figures = f"{run['error_80_m']:.2f} m after 80, {run['t_err_pct']:.2f} %, max {run['max_deviation_m']:.1f} m"
        ax.set_title(f"{route}: {figures}", fontsize=8)
        ax.tick_params(labelsize=6)
    axes.ravel()[0].legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def town_figures(quick: bool) -> tuple[dict[str, float], list[tuple]]:
    """Seconds per scan per sensor, the demo's wall time and KISS-ICP on the town: figures and table rows."""
    # First, in a process that has rendered nothing yet: its time includes building the world.
    demo = kiss_icp_run(DEMO_URI, 250 if quick else None, "sim:town")
    figures: dict[str, float] = {}
    rows = []
    for sensor in SENSORS:
        seconds, rays = seconds_per_scan(sensor, 3 if quick else 20)
        figures[f"s_per_scan_{sensor}"] = seconds
        rows.append((f"s_per_scan_{sensor}", seconds, f"{rays} rays"))

    full = open_sequence(DEMO_URI)
    if quick:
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
    note = "estimated from the per-frame time" if quick else "measured"
    rows += [
        ("demo_sequence_s", figures["demo_sequence_s"], f"{len(full)} frames, {full.path_length():.0f} m, {note}"),
        ("kiss_icp_segment_error_pct_town", demo["t_err_pct"], f"on {demo['frames']} frames ({demo['path_m']:.0f} m)"),
        ("kiss_icp_rotation_error_deg_per_100m_town", demo["r_err_deg_per_100m"], ""),
        ("kiss_icp_max_deviation_m_town", demo["max_deviation_m"], "largest position error against ground truth"),
        ("kiss_icp_s_per_frame", figures["kiss_icp_s_per_frame"], ""),
    ]
    return figures, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer scans, estimated demo time, short KISS-ICP runs")
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--data", default=os.environ.get("LOOPCLOSURE_TEST_DATA"), help="folder with kitti_gt_poses/")
    parser.add_argument("--routes", default=",".join(ROUTES), help="comma-separated KITTI routes to drive")
    parser.add_argument("--frames", type=int, default=None, help="frames per route (default: all; --quick: 80)")
    parser.add_argument("--start", type=int, default=0, help="first pose of each route's window")
    parser.add_argument("--routes-only", action="store_true", help="skip the sensor timings and the town")
    parser.add_argument("--plot", default=None, help="PNG of each route's ground truth and KISS-ICP from above")
    args = parser.parse_args()

    figures: dict[str, float] = {}
    if not args.routes_only:
        figures, rows = town_figures(args.quick)
        print_table("simulator", ["figure", "value", "note"], rows)

    if args.data is None:
        print("KITTI routes skipped: pass --data DIR (with kitti_gt_poses/) or set LOOPCLOSURE_TEST_DATA")
    else:
        routes = tuple(route.strip() for route in args.routes.split(",") if route.strip())
        frames = args.frames or (QUICK_ROUTE_FRAMES if args.quick else None)
        route_figs, route_rows, runs = route_figures(Path(args.data), routes, frames, args.start)
        figures.update(route_figs)
        if args.plot:
            plot_routes(runs, args.plot)
        headers = [
            "route",
            "error after 80 frames [m]",
            "segment error [%]",
            "vs the file [%]",
            "worst 100 m [%]",
            "max dev [m]",
            "run",
        ]
        print_table("KISS-ICP on KITTI's routes (targets: < 1 m, 0.3-1.5 %)", headers, route_rows)
    save_benchmark(args.json, figures, machine_info())


if __name__ == "__main__":
    main()
