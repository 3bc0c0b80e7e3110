"""The outputs folder of a SLAM run; every file is written atomically (temporary file, then rename).

| file | content |
|---|---|
| ``poses_kitti.txt`` / ``poses_tum.txt`` | optimised pose per frame (KITTI 3x4, TUM), full precision |
| ``odometry_poses_kitti.txt`` | the front end's poses of the same frames (before loop closure) |
| ``gt_poses_kitti.txt`` | ground truth of the same frames re-expressed in the first frame, when the sequence has it |
| ``loops.csv`` | every verified candidate: keyframe and frame indices, scores, accepted/reason, ``T_match_query`` |
| ``graph.g2o`` | keyframe pose graph: vertices, odometry and loop edges, priors (``EDGE_SE3_PRIOR``) |
| ``map.ply`` | binary little-endian PLY, float32 ``x y z intensity``, keyframe clouds at their optimised poses |
| ``map.lcmap`` | the loop closer's map file (``loopclosure localize`` / ``map merge``) |
| ``summary.json`` | counts, per-stage timings and Hz, ATE / KITTI segment error before and after (with GT) |
| ``config.yaml`` | the configuration of the run |
| ``trajectory.png`` | odometry vs optimised vs ground truth, accepted loops as segments, position error over time |

``loopclosure localize`` writes ``poses_tum.txt`` (map frame) and ``localize.csv`` (one row per keyframe attempt).

Poses are ``T_world_sensor`` at the end of each sweep in the frame of the first registered scan.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from loopclosure.geometry import (
    atomic_write,
    invert,
    rotation_angle,
    transform_points,
    write_kitti_poses,
    write_tum_poses,
)
from loopclosure.types import LoopConstraint

if TYPE_CHECKING:
    from loopclosure.slam import LocalizeResult, SlamResult, SlamRun

LOOP_COLUMNS = [
    "query_keyframe",
    "match_keyframe",
    "query_frame",
    "match_frame",
    "descriptor_distance",
    "fitness",
    "inlier_ratio",
    "accepted",
    "reason",
] + [f"t{r}{c}" for r in range(3) for c in range(4)]


def write_outputs(run: SlamRun, result: SlamResult) -> None:
    """Write every file of the outputs folder (the table in the module docstring)."""
    out = Path(run.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(out / "poses_kitti.txt", result.poses)
    write_tum_poses(out / "poses_tum.txt", result.stamps, result.poses)
    write_kitti_poses(out / "odometry_poses_kitti.txt", result.odometry_poses)
    gt = run._ground_truth(len(result.poses))
    if gt is not None:
        write_kitti_poses(out / "gt_poses_kitti.txt", gt)
    write_loops_csv(out / "loops.csv", result.constraints, result.keyframe_frames)
    if result.keyframe_frames:
        result.closer.graph.write_g2o(out / "graph.g2o")
        if run.config.output.save_map:
            result.closer.save(out / "map.lcmap")
    optimised = result.closer.optimized_poses()
    write_map_ply(out / "map.ply", run.map_clouds, [optimised[k] for k in range(len(run.map_clouds))], run.config)
    with atomic_write(out / "config.yaml") as handle:
        handle.write(run.config.to_yaml())
    if run.config.output.plot and len(result.poses):
        plot_trajectory(out / "trajectory.png", result, gt, optimised)
    write_json(out / "summary.json", result.summary)


# ---------------------------------------------------------------------------------------------- files
def write_loops_csv(path: Path, constraints: list[LoopConstraint], keyframe_frames: list[int]) -> None:
    with atomic_write(path, "w") as handle:
        writer = csv.writer(handle)
        writer.writerow(LOOP_COLUMNS)
        for con in constraints:
            writer.writerow(
                [
                    con.query_id,
                    con.match_id,
                    _frame_of(con.query_id, keyframe_frames),
                    _frame_of(con.match_id, keyframe_frames),
                    repr(float(con.descriptor_distance)),
                    repr(float(con.fitness)),
                    repr(float(con.inlier_ratio)),
                    int(con.accepted),
                    con.reason,
                    *(repr(float(v)) for v in np.asarray(con.relative_pose)[:3, :4].reshape(-1)),
                ]
            )


def _frame_of(keyframe_id: int, keyframe_frames: list[int]) -> int:
    return keyframe_frames[keyframe_id] if 0 <= keyframe_id < len(keyframe_frames) else -1


def write_map_ply(path: Path, clouds, poses: list[np.ndarray], config) -> None:
    """Keyframe clouds placed at their optimised poses, merged and voxel-downsampled, as a binary PLY."""
    from odometry.frontend import voxel_first_indices

    if clouds:
        xyz = np.concatenate(
            [transform_points(T, c.astype(np.float64)) for (c, _), T in zip(clouds, poses, strict=True)]
        )
        intensity = np.concatenate([np.zeros(len(c), np.float32) if i is None else i for c, i in clouds])
        keep = voxel_first_indices(xyz, config.output.map_voxel_size)
        xyz, intensity = xyz[keep], intensity[keep]
    else:
        xyz, intensity = np.zeros((0, 3)), np.zeros(0, np.float32)
    vertices = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    vertices["x"], vertices["y"], vertices["z"] = xyz.T
    vertices["intensity"] = intensity
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\n"
        "property float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    with atomic_write(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertices.tobytes())


def write_json(path: Path, data: dict) -> None:
    with atomic_write(path) as handle:
        json.dump(_jsonable(data), handle, indent=2, allow_nan=False)
        handle.write("\n")


def _jsonable(value):
    """NaN/inf become null (strict JSON); numpy scalars and arrays become Python numbers and lists."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_localization(out: Path, result: LocalizeResult) -> None:
    """poses_tum.txt (map frame, the frames from the first successful localisation on) and localize.csv."""
    out.mkdir(parents=True, exist_ok=True)
    known = np.isfinite(result.poses).all(axis=(1, 2))
    write_tum_poses(out / "poses_tum.txt", result.stamps[known], result.poses[known])
    with atomic_write(out / "localize.csv") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", "success", "match_keyframe", "fitness", "inlier_ratio", "descriptor_distance"])
        for frame, found in result.attempts:
            if found is None:
                writer.writerow([frame, 0, -1, "nan", "nan", "nan"])
            else:
                writer.writerow(
                    [
                        frame,
                        1,
                        found.match_id,
                        repr(found.fitness),
                        repr(found.inlier_ratio),
                        repr(found.descriptor_distance),
                    ]
                )


# ---------------------------------------------------------------------------------------------- metrics
def trajectory_metrics(gt: np.ndarray, odometry: np.ndarray, optimised: np.ndarray) -> dict:
    """ATE (SE(3)-aligned RMSE) and KITTI segment error of the odometry and of the optimised trajectory."""
    from eval.metrics.trajectory import ate, kitti_segment_error

    out = {}
    for name, poses in (("odometry", odometry), ("optimised", optimised)):
        try:
            ate_result = ate(gt, poses, align="se3")
        except ValueError as err:  # too few poses, degenerate path
            out[name] = {"error": str(err)}
            continue
        kitti = kitti_segment_error(gt, poses)
        out[name] = {
            "ate_rmse_m": ate_result["rmse"],
            "ate_max_m": ate_result["max"],
            "ate_rotation_rmse_deg": ate_result["rotation_rmse_deg"],
            "kitti_t_pct": kitti["t_pct"],
            "kitti_r_deg_per_100m": kitti["r_deg_per_100m"],
            "kitti_segments": kitti["segments"],
        }
    return out


def loop_ground_truth_errors(
    gt: np.ndarray, accepted: list[LoopConstraint], keyframe_frames: list[int]
) -> list[dict[str, float]]:
    """For each accepted loop: how far its ``T_match_query`` is from the ground-truth relative pose."""
    errors = []
    for con in accepted:
        q, m = keyframe_frames[con.query_id], keyframe_frames[con.match_id]
        truth = invert(gt[m]) @ gt[q]
        error = invert(truth) @ con.relative_pose
        errors.append(
            {
                "query_keyframe": con.query_id,
                "match_keyframe": con.match_id,
                "translation_m": float(np.linalg.norm(error[:3, 3])),
                "rotation_deg": math.degrees(float(rotation_angle(error))),
                "gt_distance_m": float(np.linalg.norm(truth[:3, 3])),
            }
        )
    return errors


# ---------------------------------------------------------------------------------------------- plot
def plot_trajectory(path: Path, result: SlamResult, gt: np.ndarray | None, optimised: dict[int, np.ndarray]) -> None:
    """Top view of odometry, optimised and ground-truth paths with accepted loops; position error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 if gt is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(7 * panels, 6.5), squeeze=False)
    ax = axes[0, 0]
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], color="black", lw=1.2, label="ground truth")
    ax.plot(result.odometry_poses[:, 0, 3], result.odometry_poses[:, 1, 3], color="tab:orange", lw=1, ls="--")
    ax.lines[-1].set_label("odometry (KISS-ICP)")
    ax.plot(result.poses[:, 0, 3], result.poses[:, 1, 3], color="tab:blue", lw=1.2, label="optimised")
    for k, con in enumerate(result.accepted_loops):
        a, b = optimised[con.query_id][:3, 3], optimised[con.match_id][:3, 3]
        ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:red", lw=1.5, label="accepted loop" if k == 0 else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    loops = len(result.accepted_loops)
    ax.set_title(f"{result.summary.get('sequence', '')}: {len(result.poses)} frames, {loops} loops")
    ax.legend(loc="best", fontsize=8)
    if gt is not None:
        err = axes[0, 1]
        frames = np.arange(len(result.poses))
        for poses, label, colour in (
            (result.odometry_poses, "odometry", "tab:orange"),
            (result.poses, "optimised", "tab:blue"),
        ):
            err.plot(frames, np.linalg.norm(poses[:, :3, 3] - gt[:, :3, 3], axis=1), color=colour, label=label)
        metrics = result.summary.get("metrics", {})
        before = metrics.get("odometry", {}).get("ate_rmse_m")
        after = metrics.get("optimised", {}).get("ate_rmse_m")
        if before is not None and after is not None:
            err.set_title(f"position error (first-frame anchored); ATE {before:.2f} -> {after:.2f} m")
        err.set_xlabel("frame")
        err.set_ylabel("error (m)")
        err.legend(loc="best", fontsize=8)
        err.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- table
STAGES = (
    "read",
    "odometry",
    "descriptor",
    "icp_preparation",
    "retrieval",
    "verification",
    "pose_graph",
    "final_optimisation",
    "outputs",
)


def summary_rows(summary: dict) -> list[tuple[str, str]]:
    """The end-of-run table: counts, ATE and KITTI error before -> after, Hz per stage."""
    rows = [
        ("frames", f"{summary['frames']} ({summary['frames_skipped']} skipped)"),
        ("keyframes", str(summary["keyframes"])),
        ("loop candidates verified", str(summary["candidates"])),
        ("loops accepted", str(summary["loops_accepted"])),
    ]
    if "loops_false" in summary:
        rows.append(("false loops (vs ground truth)", str(summary["loops_false"])))
    metrics = summary.get("metrics", {})
    before, after = metrics.get("odometry", {}), metrics.get("optimised", {})
    if "ate_rmse_m" in before and "ate_rmse_m" in after:
        rows.append(("ATE RMSE odometry -> optimised", f"{before['ate_rmse_m']:.3f} m -> {after['ate_rmse_m']:.3f} m"))
        if before.get("kitti_segments"):
            rows.append(
                ("KITTI t_err odometry -> optimised", f"{before['kitti_t_pct']:.2f} % -> {after['kitti_t_pct']:.2f} %")
            )
    for stage in STAGES:
        timing = summary["timings"].get(stage)
        if timing and timing["calls"]:
            rows.append((f"{stage} Hz", f"{timing['hz']:.1f} ({timing['ms_per_call']:.1f} ms x {timing['calls']})"))
    rows.append(("end to end", f"{summary['fps']:.1f} frames/s, {summary['wall_s']:.1f} s"))
    if summary.get("interrupted"):
        rows.append(("interrupted", summary["interrupted"]))
    return rows
