"""summary.json of a run (counts, per-stage timings, trajectory figures and loop errors against the ground
truth) and the table the CLI prints from it."""

from __future__ import annotations

import numpy as np

from loopclosure.slam.result import SlamResult
from loopclosure.slam.timing import STAGES
from loopclosure.types import LoopConstraint
from odometry.base.loop_truth import TRUE_LOOP_ROTATION_DEG, TRUE_LOOP_TRANSLATION_M, LoopTruth, loop_truth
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
    """The content of summary.json; ``metrics``, ``loops_false``, ``loop_truth`` (its thresholds) and
    ``loop_errors`` only with ground truth: a loop is false when its relative pose is off the ground truth's
    (`odometry.base.loop_truth`), however near or far apart its two poses are.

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
        # keyframes whose roll and pitch a gravity factor holds (0: the drift gate never opened); None: off
        "gravity_keyframes": sum(f.kind == "gravity" for f in result.closer.graph.active_factors)
        if result.config.loop_closer.gravity.enabled
        else None,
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
        output = result.config.output
        truth = accepted_loop_truth(gt, accepted, result.keyframe_frames, output.false_loop_m, output.false_loop_deg)
        summary["loops_false"] = truth.false_count
        summary["loop_truth"] = truth.thresholds()
        summary["loop_errors"] = [
            {
                "query_keyframe": con.query_id,
                "match_keyframe": con.match_id,
                "translation_m": float(truth.translation_error_m[i]),
                "rotation_deg": float(truth.rotation_error_deg[i]),
                "gt_distance_m": float(truth.gt_distance_m[i]),
                "true": bool(truth.true[i]),
            }
            for i, con in enumerate(accepted)
        ]
    return summary


def _figures_or_error(gt: np.ndarray, poses: np.ndarray) -> dict:
    try:
        return trajectory_figures(gt, poses)
    except ValueError as err:  # PoseMismatchError: too few poses, degenerate path
        return {"error": str(err)}


def accepted_loop_truth(
    gt: np.ndarray,
    accepted: list[LoopConstraint],
    keyframe_frames: list[int],
    translation_m: float = TRUE_LOOP_TRANSLATION_M,
    rotation_deg: float = TRUE_LOOP_ROTATION_DEG,
) -> LoopTruth:
    """`odometry.base.loop_truth.loop_truth` of a run's accepted loops (keyframe ids -> frames)."""
    return loop_truth(
        gt,
        [keyframe_frames[c.query_id] for c in accepted],
        [keyframe_frames[c.match_id] for c in accepted],
        np.array([c.relative_pose for c in accepted]).reshape(-1, 4, 4),
        translation_m,
        rotation_deg,
    )


def summary_rows(summary: dict) -> list[tuple[str, str]]:
    """The end-of-run table: counts, ATE and KITTI error before -> after, Hz per stage."""
    rows = [
        ("frames", f"{summary['frames']} ({summary['frames_skipped']} skipped)"),
        ("keyframes", str(summary["keyframes"])),
        ("loop candidates verified", str(summary["candidates"])),
        ("loops accepted", str(summary["loops_accepted"])),
    ]
    if summary.get("gravity_keyframes") is not None:
        rows.append(("keyframes held to gravity", f"{summary['gravity_keyframes']} of {summary['keyframes']}"))
    if "loops_false" in summary:
        truth = summary.get("loop_truth", {})
        limits = f" (off > {truth['translation_m']:g} m or {truth['rotation_deg']:g} deg)" if truth else ""
        rows.append((f"false loops{limits}", str(summary["loops_false"])))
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
