"""SLAM benchmark: every system side by side on one exported KITTI-layout sequence (HDL-64E).

    python -m eval.bench.slam [--route FILE|kitti00] [--quick] [--json PATH] [--work DIR] [--no-baseline]
                              [--export-workers N] [--replay-odometry]

Sequence: ``sim:town`` by default; with ``--route`` a simulated town built along a recorded trajectory,
``sim:trajectory?poses=FILE`` (any KITTI ground-truth file; ``kitti00`` names KITTI 00, 4,541 poses over
3.7 km with revisits along the drive, some in the opposite direction, looked up under
``$LOOPCLOSURE_TEST_DATA/kitti_gt_poses/00.txt`` or the checkout's ``../shared/data``). It is rendered once
(in ``--export-workers`` processes, two by default; ``export_s`` is its time, ``wall_s`` the whole run's,
``elapsed_s_<s>`` the time from the start until system ``<s>`` was done) into the KITTI layout, already
deskewed (the layout has no per-point times), and every system reads the same ``.bin`` scans: the KISS-ICP
odometry alone, ours with Scan Context and with MinkUNeXt-SI (each end to end, its own KISS-ICP included;
``--replay-odometry`` has the MinkUNeXt-SI run replay the Scan Context run's KISS-ICP steps instead, the same
poses in less time), the perfect-loop reference of `eval.metrics.loop_bound`, kiss-slam 0.0.2 and map_closures
2.2.0 (where their environment exists: ``loopclosure-eval compare ... --create-venv`` builds it).

Figures, per system ``<s>`` in odometry, scancontext, minkunext, perfect_loops, kiss_slam, map_closures:
``ate_<s>_m`` (SE(3)-aligned ATE RMSE), ``ate_ratio_<s>`` (over the odometry's), ``kitti_t_pct_<s>``,
``loops_<s>``, ``false_loops_<s>`` (`odometry.base.loop_truth`: relative pose off the ground truth's by more
than 1 m or 5 deg; null for the baselines, whose loops join 100 m local maps), ``missed_revisits_<s>``
(`eval.metrics.loops.RevisitParams`: 20 m stretches within 5 m of a place passed more than 30 m before, with
no true loop in them, out of ``revisits``) and ``fps_<s>`` (ours end to end, reading files included; the
baselines' frame loop). ``fps_ours`` is the Scan Context run's. A MinkUNeXt-SI run on replayed odometry has
``fps_loop_closing_minkunext`` (frames per second of its loop closing alone) and a null ``fps_minkunext``.
``peak_rss_mb``: the largest of our runs' peak memory, its loop-closing process plus its odometry process (each
run has a fresh process); ``peak_rss_odometry_process_mb`` the odometry process alone. ``trajectories.png`` in
the work folder draws every system against the ground truth.

Targets (issues 6 and 15): ours ATE <= 0.3x the odometry's and at most kiss-slam's, KITTI t% below the
odometry's, no false loop, >= 10 frames/s end to end on 2 cores, peak RSS under 4 GB. ``--quick``: the first
300 frames of ``sim:town`` (no revisit yet: a test of the wiring), or with ``--route`` the 1,200 frames of the
route with the most revisits (`quick_route_start`; KITTI 00: 2,300-3,499). A figure that could not be measured
is null, with the reason under ``skipped``. The JSON is written after each system too, with ``"complete":
false`` until the end.

An export is rendered once per ``--work`` folder and URI (`eval.baselines.export.kitti_layout`); without
``--work`` it goes to a folder under ``$XDG_CACHE_HOME/loopclosure/bench-slam`` (``~/.cache`` by default)
named after the URI, so that the next run of the same benchmark reads it instead of rendering again. Our runs'
outputs in the work folder are replaced by the next run's.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from pathlib import Path

import numpy as np

from eval.bench.common import machine_info, print_table, save_benchmark
from eval.bench.slam_systems import (
    SystemRun,
    baseline_run,
    odometry_run,
    perfect_loops_run,
    run_ours,
    system_figures,
)
from eval.metrics.loops import RevisitParams, revisit_windows
from loopclosure.descriptor import DEFAULT_WEIGHTS
from loopclosure.slam import SlamConfig
from odometry.base.errors import DataError
from odometry.base.pose_files import read_kitti_poses

URI = "sim:town?seed=1&sensor=hdl64&deskewed=1"
ROUTE_URI = "sim:trajectory?poses={path}&sensor=hdl64&deskewed=1"
#: Routes known by name: a path under the shared data folder.
ROUTES = {"kitti00": "kitti_gt_poses/00.txt"}
QUICK_FRAMES = 300
#: ``--quick`` on a route: this many frames, the stretch with the most revisits (`quick_route_start`).
QUICK_ROUTE_FRAMES = 1200
#: Stretches of the route tried by `quick_route_start` begin every this many frames.
QUICK_ROUTE_STEP = 100
BASELINES = ("kiss-slam", "map_closures")


def route_file(route: str) -> Path:
    """``route`` as a file: a path, or a name of `ROUTES` looked up in the shared data folder."""
    if route not in ROUTES:
        path = Path(route).expanduser()
        if not path.is_file():
            raise DataError(f"route {route!r} is neither a file nor one of {', '.join(ROUTES)}", path=path)
        return path.resolve()
    roots = [Path(os.environ["LOOPCLOSURE_TEST_DATA"])] if os.environ.get("LOOPCLOSURE_TEST_DATA") else []
    roots.append(Path(__file__).resolve().parents[2].parent / "shared" / "data")
    for root in roots:
        if (root / ROUTES[route]).is_file():
            return (root / ROUTES[route]).resolve()
    raise DataError(
        f"route {route}: {ROUTES[route]} not found under {', '.join(map(str, roots))} (set LOOPCLOSURE_TEST_DATA)"
    )


def benchmark_uri(route: str | None, quick: bool) -> str:
    if route is None:
        return f"{URI}&frames={QUICK_FRAMES}" if quick else URI
    path = route_file(route)
    uri = ROUTE_URI.format(path=path)
    if not quick:
        return uri
    return f"{uri}&start={quick_route_start(read_kitti_poses(path))}&frames={QUICK_ROUTE_FRAMES}"


def quick_route_start(poses: np.ndarray, frames: int = QUICK_ROUTE_FRAMES, step: int = QUICK_ROUTE_STEP) -> int:
    """First pose of the ``frames``-long stretch of ``poses`` (starting at a multiple of ``step``) with the most
    revisit windows (`eval.metrics.loops.revisit_windows`), the earliest of equals: what a short run can close.

    KITTI 00: frames 2,300-3,499 (6 revisits; its first 1,600 frames hold 2)."""
    starts = range(0, max(len(poses) - frames, 0) + 1, step)
    counts = [len(revisit_windows(poses[start : start + frames])) for start in starts]
    return starts[int(np.argmax(counts))]


def cache_folder(uri: str) -> Path:
    """The work folder of a benchmark of ``uri`` when none is given: its export is kept there for the next run."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "loopclosure" / "bench-slam" / hashlib.sha256(uri.encode()).hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--route", default=None, help="KITTI ground-truth file (or kitti00) to build the town along")
    quick = f"first {QUICK_FRAMES} frames (of a route: the {QUICK_ROUTE_FRAMES} with the most revisits)"
    parser.add_argument("--quick", action="store_true", help=quick)
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--uri", default=None, help="benchmark this sequence instead (exported to the KITTI layout)")
    parser.add_argument("--no-baseline", action="store_true", help="skip kiss-slam and map_closures")
    parser.add_argument("--work", default=None, help="folder for the export and the outputs (default: a cache folder)")
    workers = min(2, os.cpu_count() or 1)
    parser.add_argument("--export-workers", type=int, default=workers, help="processes rendering the export")
    replay = "MinkUNeXt-SI replays the Scan Context run's KISS-ICP steps (faster; no end-to-end fps for it)"
    parser.add_argument("--replay-odometry", action="store_true", help=replay)
    args = parser.parse_args()

    from eval.baselines.export import kitti_layout

    uri = args.uri or benchmark_uri(args.route, args.quick)
    work = Path(args.work) if args.work else cache_folder(uri)
    start = time.perf_counter()
    root, seq = kitti_layout(uri, work, workers=args.export_workers)
    figures: dict = {"export_s": time.perf_counter() - start}
    kitti_uri = f"kitti:{root}?seq={seq}"
    skipped: dict[str, str] = {}
    revisit = RevisitParams()

    machine = machine_info(threads=SlamConfig().frontend.max_threads)

    def checkpoint(done: list[SystemRun], finished: SystemRun) -> None:
        # The systems scored so far, so that a run stopped part way keeps them (``"complete": false``).
        figures[f"elapsed_s_{finished.key}"] = time.perf_counter() - start
        partial = dict(figures)
        for run in done:
            partial.update(system_figures(run, gt, revisit))
        save_benchmark(args.json, partial, machine, skipped=skipped, uri=uri, work=str(work), complete=False)

    sc = run_ours(kitti_uri, "scancontext", work / "ours-scancontext")
    gt = read_kitti_poses(work / "ours-scancontext" / "gt_poses_kitti.txt")
    perfect, perfect_counts = perfect_loops_run(sc, gt, revisit)
    runs: list[SystemRun] = [odometry_run(sc), sc.system, perfect]
    rss = [sc.system.peak_rss_mb]
    odometry_rss = [sc.odometry_rss_mb]
    checkpoint(runs, sc.system)
    if DEFAULT_WEIGHTS.is_file():
        replayed = sc.odometry if args.replay_odometry else None
        mk = run_ours(kitti_uri, "minkunext-si", work / "ours-minkunext", replayed)
        if replayed is not None:  # its wall time holds no odometry: not an end-to-end rate
            figures["fps_loop_closing_minkunext"] = len(mk.system.poses) / mk.system.seconds
            figures["fps_minkunext"] = mk.system.seconds = None
        runs.insert(2, mk.system)
        rss.append(mk.system.peak_rss_mb)
        odometry_rss.append(mk.odometry_rss_mb)
        checkpoint(runs, mk.system)
    else:
        skipped["minkunext"] = f"no default weights at {DEFAULT_WEIGHTS}"
    for name in () if args.no_baseline else BASELINES:
        run, reason = baseline_run(name, root, seq, work)
        if run is None:
            skipped[name.replace("-", "_")] = reason
        else:
            runs.append(run)
            checkpoint(runs, run)
    if args.no_baseline:
        skipped.update({name.replace("-", "_"): "--no-baseline" for name in BASELINES})

    for run in runs:
        figures.update(system_figures(run, gt, revisit))
    figures.update(
        perfect_counts,
        frames=len(gt),
        revisits=_revisits(gt, revisit),
        fps_ours=figures["fps_scancontext"],
        wall_s=time.perf_counter() - start,
        peak_rss_mb=max(rss),
        peak_rss_odometry_process_mb=max(odometry_rss),
    )
    for name in skipped:
        figures.update({f"{k}_{name}{u}": None for k, u in (("ate", "_m"), ("fps", ""), ("loops", ""))})
    odometry_ate = figures["ate_odometry_m"]
    for run in runs[1:]:
        if odometry_ate and figures.get(f"ate_{run.key}_m") is not None:
            figures[f"ate_ratio_{run.key}"] = figures[f"ate_{run.key}_m"] / odometry_ate
    if figures.get("fps_kiss_slam"):
        figures["fps_ratio_ours_kiss_slam"] = figures["fps_ours"] / figures["fps_kiss_slam"]

    _print_tables(uri, runs, figures, skipped)
    _plot(runs, gt, work / "trajectories.png", uri)
    save_benchmark(args.json, figures, machine, skipped=skipped, uri=uri, work=str(work), complete=True)


def _revisits(gt, revisit: RevisitParams) -> int:
    return len(revisit_windows(gt, revisit))


def _print_tables(uri: str, runs: list[SystemRun], figures: dict, skipped: dict[str, str]) -> None:
    """One row per system, in 80 columns; then every figure."""
    rows = []
    for run in runs:
        k = run.key
        rows.append(
            [
                run.label,
                figures[f"ate_{k}_m"],
                figures.get(f"ate_ratio_{k}", "-"),
                figures[f"kitti_t_pct_{k}"],
                _or_dash(figures.get(f"loops_{k}")),
                _or_dash(figures.get(f"false_loops_{k}")),
                _or_dash(figures.get(f"missed_revisits_{k}")),
                _or_dash(figures.get(f"fps_{k}")),
            ]
        )
    print_table(
        f"SLAM on {uri} ({figures['frames']} frames, {figures['revisits']} revisits)",
        ["system", "ATE m", "x odo", "KITTI t%", "loops", "false", "missed", "fps"],
        rows,
        compact=True,
    )
    print_table("figures", ["figure", "value"], [[k, v] for k, v in sorted(figures.items())])
    for name, reason in skipped.items():
        print(f"skipped {name}: {reason}")


def _or_dash(value):
    return "-" if value is None else value


def _plot(runs: list[SystemRun], gt, path: Path, uri: str) -> None:
    from odometry.base.trajectory_plot import Track, save_trajectory_figure, trajectory_figure

    tracks = [Track(r.label, r.poses, r.role) for r in runs if r.key != "perfect_loops" and len(r.poses) == len(gt)]
    figure = trajectory_figure(tracks, gt, f"{uri.split('?')[0]}: {len(gt)} frames, every system")
    print(f"wrote {save_trajectory_figure(figure, path)}")


if __name__ == "__main__":
    main()
