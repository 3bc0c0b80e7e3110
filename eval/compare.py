"""All methods side by side on one sequence: KISS-ICP odometry only, our SLAM with Scan Context and with
MinkUNeXt-SI, kiss-slam 0.0.2 and map_closures 2.2.0 (see `eval.baselines`). One report compares them.

Our runs are scored in the LiDAR frame against the sequence's ground truth; the baselines write KITTI
camera-frame poses and are scored against the camera-frame ground truth of the KITTI-layout export.

Speed is frames per second of processing: ours without producing the frames (a ``sim:`` sequence ray-casts
each scan, which ``time s`` includes), the baselines over their frame loop (reading a ``.bin`` scan is
negligible). The ratio columns divide our reference run (`reference_row`) by each row: ATE below 1 and fps
above 1 are in our favour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval import plots
from eval.report import Report
from loopclosure.descriptor import DESCRIPTORS
from loopclosure.slam.timing import FRAME_STAGES
from odometry.base.errors import LoopClosureError
from odometry.base.trajectory_metrics import trajectory_figures
from odometry.base.trajectory_plot import ROLE_STYLES, Track, save_trajectory_figure, trajectory_figure

#: The report's columns; ``time s`` is the whole run's wall time.
TABLE_HEADER = (
    "method",
    "ATE SE(3) m",
    "KITTI t %",
    "KITTI deg/100 m",
    "closures",
    "time s",
    "fps",
    "ATE ours/this",
    "fps ours/this",
    "note",
)
BASELINES = ("kiss-slam", "map_closures")


@dataclass
class MethodRow:
    name: str
    poses: np.ndarray | None
    gt: np.ndarray | None
    closures: int | None = None
    seconds: float | None = None
    note: str = ""
    fps: float | None = None
    role: str = "reference"
    #: The poses in the LiDAR frame of our runs (the baselines write camera-frame poses), for the figure.
    lidar_poses: np.ndarray | None = None

    def figures(self) -> dict:
        out = {"closures": self.closures, "seconds": self.seconds, "fps": self.fps, "note": self.note}
        if self.poses is None or self.gt is None:
            return out
        try:
            out.update(trajectory_figures(self.gt, self.poses))
        except LoopClosureError as err:
            out["note"] = f"{self.note} {err}".strip()
        return out


def _ours(uri: str, out: Path, descriptors, max_frames: int | None) -> list[MethodRow]:
    from loopclosure.slam import choose_descriptor, run_slam
    from odometry.datasets import open_sequence

    rows: list[MethodRow] = []
    sequence = open_sequence(uri)
    for name in descriptors:
        try:
            choose_descriptor(name)
        except LoopClosureError as err:
            rows.append(MethodRow(f"ours + {name}", None, None, note=f"skipped: {err}"))
            continue
        result = run_slam(sequence, out_dir=out / f"slam_{name}", descriptor=name, max_frames=max_frames)
        gt = sequence.gt_poses[: len(result.poses)] if sequence.gt_poses is not None else None
        timings = result.summary.get("timings", {})
        if not rows or all(r.name != "KISS-ICP odometry" for r in rows):
            odometry_fps = _fps(len(result.odometry_poses), timings, ("odometry",))
            odometry = result.odometry_poses
            rows.insert(0, MethodRow("KISS-ICP odometry", odometry, gt, 0, fps=odometry_fps, role="odometry"))
        seconds = result.summary.get("wall_s")
        fps = _fps(len(result.poses), timings, FRAME_STAGES)
        role = "ours" if not any(r.role == "ours" for r in rows) else "ours, second descriptor"
        loops = len(result.accepted_loops)
        rows.append(MethodRow(f"ours + {name}", result.poses, gt, loops, seconds, fps=fps, role=role))
    for row in rows:
        row.lidar_poses = row.poses
    return rows


def _fps(frames: int, timings: dict, stages) -> float | None:
    seconds = sum(timings.get(stage, {}).get("total_s", 0.0) for stage in stages)
    return frames / seconds if seconds > 0 else None


def _baselines(uri: str, out: Path, names, create_venv: bool) -> list[MethodRow]:
    from eval.baselines import venv
    from eval.baselines.common import BaselineUnavailable
    from eval.baselines.export import kitti_ground_truth, kitti_layout
    from eval.baselines.runners import TOOLS, run_baseline
    from odometry.base.geometry import invert
    from odometry.datasets.kitti import read_calib_tr

    rows, ready = [], []
    for name in names:
        try:  # before the export: it costs a full pass over the sequence
            venv.tool(TOOLS[name], create_venv)
            ready.append(name)
        except BaselineUnavailable as err:
            rows.append(MethodRow(name, None, None, note=f"skipped: {err}"))
    if not ready:
        return rows
    root, seq = kitti_layout(uri, out)
    gt = kitti_ground_truth(root, seq)
    tr = read_calib_tr(root / "sequences" / seq / "calib.txt")
    for name in ready:
        result = run_baseline(name, root, seq, out / name, create_venv)
        if not result.ok:
            rows.append(MethodRow(name, None, None, note=f"skipped: {result.skipped}"))
            continue
        unit = f" ({result.closure_unit}s)" if result.closure_unit != "frame" else ""
        closures = len(result.closures)
        row = MethodRow(result.name, result.poses, gt, closures, result.seconds, f"closures{unit}", result.fps, name)
        row.lidar_poses = invert(tr) @ result.poses @ tr
        rows.append(row)
    return rows


def reference_row(rows: list[MethodRow], figures: dict[str, dict]) -> str | None:
    """Our run the ratios divide: the last scored ``ours + ...`` row (MinkUNeXt-SI when it ran, else Scan Context)."""
    ours = [r.name for r in rows if r.name.startswith("ours") and "ate_rmse_m" in figures[r.name]]
    return ours[-1] if ours else None


def add_ratios(figures: dict[str, dict], reference: str | None) -> None:
    """``ate_ratio`` (ours / row) and ``fps_ratio`` (ours / row) into every row's figures where both exist."""
    ref = figures.get(reference, {})
    for f in figures.values():
        for key, ratio in (("ate_rmse_m", "ate_ratio"), ("fps", "fps_ratio")):
            mine, theirs = ref.get(key), f.get(key)
            f[ratio] = mine / theirs if mine is not None and theirs else None


def compare(
    uri: str,
    out_dir: str | Path,
    descriptors=DESCRIPTORS,
    baselines=BASELINES,
    create_venv: bool = False,
    max_frames: int | None = None,
) -> tuple[Path, list[MethodRow]]:
    """Run every method on ``uri`` and write ``out_dir/report.md`` + ``figures.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = _ours(uri, out, descriptors, max_frames)
    if baselines:
        rows += _baselines(uri, out, baselines, create_venv)
    report = Report(f"Comparison on {uri}", out)
    for row in rows:
        report.figures[row.name] = row.figures()
    reference = reference_row(rows, report.figures)
    add_ratios(report.figures, reference)
    table, ates = [], {}
    for row in rows:
        f = report.figures[row.name]
        table.append(
            [
                row.name,
                f.get("ate_rmse_m", float("nan")),
                f.get("kitti_t_pct", float("nan")),
                f.get("kitti_r_deg_per_100m", float("nan")),
                _opt(row.closures),
                _opt(row.seconds),
                _opt(row.fps),
                _opt(f["ate_ratio"]),
                _opt(f["fps_ratio"]),
                f["note"],
            ]
        )
        if "ate_rmse_m" in f:
            ates[row.name] = f["ate_rmse_m"]
    report.table(list(TABLE_HEADER), table)
    if reference:
        report.text(f"Ratios are {reference} divided by each row (ATE < 1 and fps > 1 favour ours).")
    if ates:
        colours = {r.name: ROLE_STYLES[r.role]["color"] for r in rows}
        bars = plots.plot_bars(ates, out / "ate.png", "ATE RMSE (m)", "Trajectory error by method", colours)
        report.image(bars, "ATE")
    figure = _trajectory_plot(uri, rows, out / "trajectories.png")
    if figure is not None:
        report.image(figure, "trajectories")
    report.write()
    return out / "report.md", rows


def _trajectory_plot(uri: str, rows: list[MethodRow], path: Path) -> Path | None:
    """Every method that ran over the whole sequence, in the LiDAR frame, against our runs' ground truth."""
    gt = next((r.gt for r in rows if r.role == "odometry" and r.gt is not None), None)
    if gt is None:
        return None
    drawn = [r for r in rows if r.lidar_poses is not None and len(r.lidar_poses) == len(gt)]
    tracks = [Track(r.name, r.lidar_poses, r.role) for r in drawn]
    return save_trajectory_figure(trajectory_figure(tracks, gt, f"comparison on {uri}"), path)


def _opt(value):
    return "" if value is None else value


__all__ = ["BASELINES", "TABLE_HEADER", "MethodRow", "add_ratios", "compare", "reference_row"]
