"""summary.json of a run (counts, per-stage timings, trajectory figures and loop errors against the ground
truth) and the table the CLI prints from it."""

from __future__ import annotations

import math

import numpy as np

from loopclosure.slam.result import SlamResult
from loopclosure.slam.timing import STAGES
from loopclosure.types import LoopConstraint
from odometry.base.geometry import invert, rotation_angle
from odometry.base.trajectory_metrics import trajectory_figures


def run_summary(
    result: SlamResult,
    frames_in_sequence: int,
    skipped: list[tuple[int, str]],
    interrupted: str | None,
    wall_s: float,
    timings: dict,
    finished: bool = True,
    stopped_by: str | None = None,
) -> dict:
    """The content of summary.json; ``metrics``, ``loops_false`` and ``loop_errors`` only with ground truth.

    ``finished``: the run processed every frame it was given. A run that did not finish says what stopped it
    in ``stopped_by`` (``SIGINT``, ``SIGTERM``, ``SIGHUP`` or ``error``, with ``interrupted`` the message); with
    ``stopped_by`` null it is still running, or was killed outright after this summary was flushed.
    """
    frames = len(result.poses)
    accepted = result.accepted_loops
    summary = {
        "sequence": result.sequence,
        "sensor": result.sensor,
        "descriptor": result.descriptor,
        "frames": frames,
        "frames_in_sequence": frames_in_sequence,
        "frames_skipped": len(skipped),
        "skipped": [{"frame": i, "reason": r} for i, r in skipped],
        "keyframes": len(result.keyframe_frames),
        "candidates": len(result.constraints),
        "loops_accepted": len(accepted),
        "loops_rejected": len(result.constraints) - len(accepted),
        "finished": finished,
        "stopped_by": stopped_by,
        "interrupted": interrupted,
        "wall_s": wall_s,
        "fps": frames / wall_s if wall_s > 0 else float("nan"),
        "timings": timings,
    }
    gt = result.gt_poses
    if gt is not None:
        summary["metrics"] = {
            name: _figures_or_error(gt, poses)
            for name, poses in (("odometry", result.odometry_poses), ("optimised", result.poses))
        }
        errors = loop_ground_truth_errors(gt, accepted, result.keyframe_frames)
        false_loop_m = result.config.output.false_loop_m
        summary["loops_false"] = int(sum(e["translation_m"] > false_loop_m for e in errors))
        summary["loop_errors"] = errors
    return summary


def _figures_or_error(gt: np.ndarray, poses: np.ndarray) -> dict:
    try:
        return trajectory_figures(gt, poses)
    except ValueError as err:  # PoseMismatchError: too few poses, degenerate path
        return {"error": str(err)}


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
