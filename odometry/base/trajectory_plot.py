"""The one trajectory figure of a SLAM run or a comparison: ``trajectory.png``, the report's and ``compare``'s.

Three panels: the top view (start and end marked, arrows in the direction of travel, accepted loops as
segments with a dot at each end, false ones crossed), the position error along the route and the height along
the route. Every estimate is SE(3)-aligned to the ground truth first, the alignment of the ATE (another one
where the caller asks): the titles say so, and the RMS of each error curve is that estimate's ATE. Without a
ground truth the estimates are drawn as they are, in the frame of their first pose, and the titles say that.

One colour per role in every figure (`ROLE_STYLES`): ground truth a wide grey band under the others, so that
it shows around an estimate that follows it; odometry orange; ours blue (a second descriptor of ours teal);
baselines green and purple; loops red.
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from odometry.base.files import atomic_write
from odometry.base.geometry import cumulative_distance
from odometry.base.trajectory_metrics import Alignment, align_trajectory

#: Line style of each role (matplotlib keyword arguments).
ROLE_STYLES: dict[str, dict] = {
    "ground truth": {"color": "#a8a8a8", "lw": 5.0, "alpha": 0.8, "zorder": 1, "solid_capstyle": "round"},
    "odometry": {"color": "#ff7f0e", "lw": 1.2, "zorder": 3},
    "ours": {"color": "#1f4fb4", "lw": 1.4, "zorder": 4},
    "ours, second descriptor": {"color": "#17a5b8", "lw": 1.4, "zorder": 4},
    "kiss-slam": {"color": "#2ca02c", "lw": 1.2, "zorder": 3},
    "map_closures": {"color": "#9467bd", "lw": 1.2, "zorder": 3},
    "reference": {"color": "#7f7f7f", "lw": 1.0, "ls": ":", "zorder": 2},
}
LOOP_COLOUR = "#d62728"
#: Markers of the start and the end of the route.
START_STYLE = {"marker": "o", "ms": 13, "mfc": "none", "mec": "black", "mew": 2.0, "ls": "none", "zorder": 7}
END_STYLE = {"marker": "s", "ms": 6, "mfc": "black", "mec": "black", "ls": "none", "zorder": 6}
DIRECTION_ARROWS = 7
#: How the titles name each alignment.
ALIGNMENT_NOTES = {
    "se3": "SE(3)-aligned to the ground truth (as the ATE)",
    "sim3": "Sim(3)-aligned to the ground truth",
    "origin": "first poses aligned",
    "none": "first-frame anchored, not aligned",
}


@dataclass
class Track:
    """One trajectory to draw: (M, 4, 4) poses by frame, its legend label and its role (a `ROLE_STYLES` key)."""

    label: str
    poses: np.ndarray
    role: str


@dataclass
class Loops:
    """Accepted loops drawn on one track: (K, 2) ``(query_frame, match_frame)``, and which are true."""

    frames: np.ndarray
    on: str
    true: np.ndarray | None = None


def up_axis(u: int, v: int) -> tuple[int, float]:
    """The axis that is not in the ground plane and its sign for "up" (KITTI camera frames point y down)."""
    axis = ({0, 1, 2} - {u, v}).pop()
    return axis, (-1.0 if axis == 1 else 1.0)


def ground_plane_axes(points: np.ndarray) -> tuple[int, int]:
    """The two axes of largest spread: x-y for LiDAR/world frames, x-z for KITTI camera-frame poses."""
    if points.shape[1] < 3:
        return 0, 1
    u, v = sorted(np.argsort(np.ptp(points, axis=0))[1:])
    return int(u), int(v)


def trajectory_figure(
    tracks: list[Track],
    gt: np.ndarray | None,
    title: str,
    loops: Loops | None = None,
    align: Alignment = "se3",
):
    """The three-panel `matplotlib.figure.Figure` (no pyplot state) of ``tracks`` against ``gt``, each track
    aligned to ``gt`` by ``align`` (`odometry.base.trajectory_metrics.align_trajectory`) when it has as many poses."""
    from matplotlib.figure import Figure

    drawn = {t.label: _aligned(gt, t.poses, align) for t in tracks}
    fig = Figure(figsize=(14, 7.5))
    grid = fig.add_gridspec(2, 2, width_ratios=(1.15, 1.0))
    top, error, height = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
    reference = gt if gt is not None else drawn[tracks[0].label]
    u, v = ground_plane_axes(reference[:, :3, 3])
    up, sign = up_axis(u, v)
    aligned = gt is not None and all(len(p) == len(gt) for p in drawn.values())
    frame_note = ALIGNMENT_NOTES[align] if aligned else ALIGNMENT_NOTES["none"]

    if gt is not None:
        _line(top, gt[:, :3, 3][:, [u, v]], "ground truth", "ground truth")
        _line(height, np.c_[np.arange(len(gt)), sign * gt[:, up, 3]], "ground truth", None)
    for track in tracks:
        xyz = drawn[track.label][:, :3, 3]
        label = track.label
        if aligned:
            rmse = float(np.sqrt(np.mean(np.sum((xyz - gt[:, :3, 3]) ** 2, axis=1))))
            errors = np.linalg.norm(xyz - gt[:, :3, 3], axis=1)
            _line(error, np.c_[np.arange(len(errors)), errors], track.role, f"{label} (ATE {rmse:.3f} m)")
        _line(top, xyz[:, [u, v]], track.role, label)
        _line(height, np.c_[np.arange(len(xyz)), sign * xyz[:, up]], track.role, None)
    _route_markers(top, reference[:, :3, 3][:, [u, v]], reference)
    if loops is not None and len(loops.frames):
        _draw_loops(top, drawn[loops.on][:, :3, 3][:, [u, v]], loops)
        if aligned:
            _loop_ticks(error, loops)
    top.set(xlabel=f"{'xyz'[u]} (m)", ylabel=f"{'xyz'[v]} (m)", title=f"top view, {frame_note}")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize=8, framealpha=0.85)
    if aligned:
        error.set(xlabel="frame", ylabel="position error (m)", title="position error after the same alignment")
        error.set_ylim(bottom=0)
        error.grid(alpha=0.3)
        error.legend(loc="best", fontsize=8, framealpha=0.85)
    else:
        error.set_axis_off()
        error.text(0.5, 0.5, "no ground truth: no error to show", ha="center", va="center", transform=error.transAxes)
    height.set(xlabel="frame", ylabel=f"height, {'-' if sign < 0 else ''}{'xyz'[up]} (m)")
    height.set_title("height along the route, same alignment" if aligned else "height along the route")
    height.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_trajectory_figure(fig, path: str | PathLike[str], dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=dpi)
    return path


def _aligned(gt: np.ndarray | None, poses: np.ndarray, align: Alignment) -> np.ndarray:
    if gt is None or len(gt) != len(poses) or len(poses) < 3:
        return poses
    return align_trajectory(gt, poses, align)[0]


def _line(ax, points: np.ndarray, role: str, label: str | None) -> None:
    ax.plot(points[:, 0], points[:, 1], label=label, **ROLE_STYLES[role])


def _route_markers(ax, points: np.ndarray, poses: np.ndarray) -> None:
    """Start, end, and arrows along the route in the direction of travel."""
    ax.plot(*points[0], label="start", **START_STYLE)
    ax.plot(*points[-1], label="end", **END_STYLE)
    travelled = cumulative_distance(poses)
    if len(points) < 3 or travelled[-1] <= 0:
        return
    span = max(np.ptp(points, axis=0).max() * 0.025, 1e-6)
    for s in travelled[-1] * (np.arange(DIRECTION_ARROWS) + 0.5) / DIRECTION_ARROWS:
        i = int(np.searchsorted(travelled, s))
        j = int(np.searchsorted(travelled, travelled[i] + span))
        if j >= len(points) or np.allclose(points[i], points[j]):
            continue
        ax.annotate(
            "",
            xy=points[j],
            xytext=points[i],
            arrowprops={"arrowstyle": "-|>,head_width=0.45,head_length=0.9", "color": "black", "lw": 1.2},
            zorder=7,
        )


def _draw_loops(ax, points: np.ndarray, loops: Loops) -> None:
    frames = np.asarray(loops.frames, dtype=int).reshape(-1, 2)
    true = np.ones(len(frames), bool) if loops.true is None else np.asarray(loops.true, bool)
    for k, (q, m) in enumerate(frames):
        ax.plot(*points[[q, m]].T, color=LOOP_COLOUR, lw=1.3, alpha=0.9, zorder=5, ls="-" if true[k] else "--")
    count = f" ({true.sum()} true, {(~true).sum()} false)" if loops.true is not None else ""
    ax.scatter(*points[frames[true].ravel()].T, s=14, color=LOOP_COLOUR, zorder=5, label=f"loop{count}")
    if (~true).any():
        ax.scatter(*points[frames[~true, 0]].T, s=70, marker="x", color="black", lw=2, zorder=6, label="false loop")


def _loop_ticks(ax, loops: Loops) -> None:
    """Where along the route loops were closed: ticks at the query frames on the error panel's floor."""
    frames = np.asarray(loops.frames, dtype=int).reshape(-1, 2)[:, 0]
    ax.plot(frames, np.zeros(len(frames)), "|", color=LOOP_COLOUR, ms=14, mew=1.5, label="loop (query frame)")


__all__ = [
    "LOOP_COLOUR",
    "ROLE_STYLES",
    "Loops",
    "Track",
    "ground_plane_axes",
    "save_trajectory_figure",
    "trajectory_figure",
]
