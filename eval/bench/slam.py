"""SLAM benchmark on ``sim:town`` (HDL-64E): odometry only, our SLAM with Scan Context and with MinkUNeXt-SI,
and kiss-slam 0.0.2, all on the same exported KITTI-layout sequence, side by side.

    python -m eval.bench.slam [--quick] [--json PATH] [--uri URI] [--no-baseline]

Every system reads the same ``.bin`` scans (the simulator renders once, into the export), so frames per
second are those of SLAM alone, reading files included. The KITTI layout has no per-point times, so the
sequence is rendered already deskewed (``deskewed=1``): neither system could undo the distortion.

Figures: ``ate_odometry_m`` (KISS-ICP front end alone), ``ate_scancontext_m``, ``ate_minkunext_m``,
``ate_kiss_slam_m`` (SE(3)-aligned ATE RMSE), KITTI segment errors, accepted and ``false_loops_*`` (accepted
loops whose relative pose is off the ground truth by more than 2 m), ``fps_ours`` (Scan Context run, end to
end), ``fps_kiss_slam`` (its frame loop), ``peak_rss_mb`` (this process: our loop closers),
``peak_rss_odometry_process_mb`` (the largest of our child processes: KISS-ICP's; kiss-slam is in neither).
``ate_perfect_loops_m`` is what the route lets loops correct (`eval.metrics.loop_bound`): the Scan Context
run's own keyframes and pose graph given the ground-truth loop at every true revisit; ``ate_ratio_*`` divide
by the odometry ATE.
Targets (issue 6): ATE after loop closure <= 0.3x odometry ATE, zero false loops, >= 10 frames/s on 2 cores,
ATE and speed at least as good as kiss-slam. ``--quick`` runs the first 300 frames (no revisit yet: a smoke
test of the wiring). A figure that could not be measured (no default MinkUNeXt-SI weights, no kiss-slam
environment) is null, with the reason under ``skipped``.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from eval.bench.common import machine_info, print_table, save_benchmark
from eval.metrics.loop_bound import perfect_loop_poses
from loopclosure.descriptor import DEFAULT_WEIGHTS
from loopclosure.slam import SlamConfig, SlamResult, run_slam
from odometry.base.pose_files import read_kitti_poses
from odometry.base.trajectory_metrics import trajectory_figures

URI = "sim:town?seed=1&sensor=hdl64&deskewed=1"
QUICK_FRAMES = 300


def _ours(kitti_uri: str, descriptor: str, out: Path) -> tuple[SlamResult, float]:
    start = time.perf_counter()
    result = run_slam(kitti_uri, SlamConfig(), out, descriptor=descriptor)
    return result, time.perf_counter() - start


def _metrics(result: SlamResult, which: str) -> dict:
    return result.summary.get("metrics", {}).get(which, {})


def _trajectory(system: str, figures: dict) -> dict:
    """A system's ATE and KITTI error (`trajectory_figures` names) under the benchmark's figure names."""
    return {f"ate_{system}_m": figures.get("ate_rmse_m"), f"kitti_t_{system}_pct": figures.get("kitti_t_pct")}


def _perfect_loops(result: SlamResult, config: SlamConfig) -> dict:
    gt = read_kitti_poses(result.out_dir / "gt_poses_kitti.txt")
    bound = perfect_loop_poses(
        gt,
        result.odometry_poses,
        result.stamps,
        result.keyframe_frames,
        config.loop_closer.posegraph,
        exclude_recent_m=config.loop_closer.detector.exclude_recent_m,
        final_iterations=config.final_iterations,
    )
    return {**trajectory_figures(gt, bound.poses), "loops": len(bound.loops), "rejected": len(bound.rejected)}


def _kiss_slam(root: Path, seq: str, work: Path):
    from eval.baselines.export import kitti_ground_truth
    from eval.baselines.runners import run_baseline

    result = run_baseline("kiss-slam", root, seq, work / "kiss-slam")
    if not result.ok:
        return None, result.skipped
    gt = kitti_ground_truth(root, seq)
    n = min(len(gt), len(result.poses))
    return {
        **trajectory_figures(gt[:n], result.poses[:n]),
        "closures": len(result.closures),
        "fps": result.fps,
        "seconds": result.seconds,
    }, None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"first {QUICK_FRAMES} frames only")
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--uri", default=URI, help="sequence to benchmark (exported to the KITTI layout)")
    parser.add_argument("--no-baseline", action="store_true", help="skip kiss-slam")
    parser.add_argument("--work", default=None, help="folder for the export and the outputs (default: temporary)")
    args = parser.parse_args()

    from eval.baselines.export import kitti_layout

    uri = f"{args.uri}&frames={QUICK_FRAMES}" if args.quick else args.uri
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-slam-"))
    export_start = time.perf_counter()
    root, seq = kitti_layout(uri, work)
    export_s = time.perf_counter() - export_start
    kitti_uri = f"kitti:{root}?seq={seq}"

    figures: dict = {"export_s": export_s}
    skipped: dict[str, str] = {}
    rows = []

    sc, sc_wall = _ours(kitti_uri, "scancontext", work / "ours-scancontext")
    odo, opt = _metrics(sc, "odometry"), _metrics(sc, "optimised")
    figures.update(
        **_trajectory("odometry", odo),
        **_trajectory("scancontext", opt),
        loops_scancontext=sc.summary["loops_accepted"],
        false_loops_scancontext=sc.summary.get("loops_false"),
        fps_ours=len(sc.poses) / sc_wall,
        frames=len(sc.poses),
    )
    rows.append(["KISS-ICP odometry (our front end)", odo.get("ate_rmse_m"), odo.get("kitti_t_pct"), "-", "-", "-"])
    rows.append(
        [
            "ours + Scan Context",
            opt.get("ate_rmse_m"),
            opt.get("kitti_t_pct"),
            sc.summary["loops_accepted"],
            sc.summary.get("loops_false"),
            figures["fps_ours"],
        ]
    )
    bound = _perfect_loops(sc, SlamConfig())
    figures.update(
        **_trajectory("perfect_loops", bound),
        perfect_loops=bound["loops"],
        perfect_loops_rejected=bound["rejected"],
    )
    rows.append(
        ["ours, perfect loop at every revisit", bound["ate_rmse_m"], bound["kitti_t_pct"], bound["loops"], 0, "-"]
    )

    if DEFAULT_WEIGHTS.is_file():
        mk, mk_wall = _ours(kitti_uri, "minkunext-si", work / "ours-minkunext")
        m = _metrics(mk, "optimised")
        figures.update(
            **_trajectory("minkunext", m),
            loops_minkunext=mk.summary["loops_accepted"],
            false_loops_minkunext=mk.summary.get("loops_false"),
            fps_minkunext=len(mk.poses) / mk_wall,
        )
        rows.append(
            [
                "ours + MinkUNeXt-SI",
                m.get("ate_rmse_m"),
                m.get("kitti_t_pct"),
                mk.summary["loops_accepted"],
                mk.summary.get("loops_false"),
                figures["fps_minkunext"],
            ]
        )
    else:
        figures.update(ate_minkunext_m=None, false_loops_minkunext=None)
        skipped["minkunext-si"] = f"no default weights at {DEFAULT_WEIGHTS}"
        rows.append(["ours + MinkUNeXt-SI", "missing weights", "", "", "", ""])
    figures["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    # Before kiss-slam runs: the largest of our finished children, i.e. the odometry process (or a reader).
    figures["peak_rss_odometry_process_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0

    if args.no_baseline:
        figures.update(ate_kiss_slam_m=None, fps_kiss_slam=None)
        skipped["kiss-slam"] = "--no-baseline"
    else:
        kiss, reason = _kiss_slam(root, seq, work)
        if kiss is None:
            figures.update(ate_kiss_slam_m=None, fps_kiss_slam=None)
            skipped["kiss-slam"] = reason
            rows.append(["kiss-slam 0.0.2", "skipped", reason[:60], "", "", ""])
        else:
            figures.update(
                **_trajectory("kiss_slam", kiss),
                closures_kiss_slam=kiss["closures"],
                fps_kiss_slam=kiss["fps"],
            )
            rows.append(
                ["kiss-slam 0.0.2", kiss["ate_rmse_m"], kiss["kitti_t_pct"], kiss["closures"], "n/a", kiss["fps"]]
            )

    odometry_ate = figures["ate_odometry_m"]
    for system in ("scancontext", "minkunext", "perfect_loops", "kiss_slam"):
        if odometry_ate and figures.get(f"ate_{system}_m") is not None:
            figures[f"ate_ratio_{system}"] = figures[f"ate_{system}_m"] / odometry_ate
    if figures.get("fps_kiss_slam"):
        figures["fps_ratio_ours_kiss_slam"] = figures["fps_ours"] / figures["fps_kiss_slam"]
    print_table(
        f"SLAM on {uri} ({figures['frames']} frames)",
        ["system", "ATE RMSE (m)", "KITTI t (%)", "loops", "false loops", "frames/s"],
        rows,
    )
    print_table("figures", ["figure", "value"], [[k, v] for k, v in sorted(figures.items())])
    for name, reason in skipped.items():
        print(f"skipped {name}: {reason}")
    machine = machine_info(threads=SlamConfig().frontend.max_threads)
    # why a figure is null, and what was measured, beside the figures
    save_benchmark(args.json, figures, machine, skipped=skipped, uri=uri)


if __name__ == "__main__":
    main()
