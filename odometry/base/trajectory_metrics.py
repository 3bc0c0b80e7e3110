"""Trajectory error: ATE after SE(3) / Sim(3) / first-pose alignment, RPE, and the KITTI devkit segment error.

`trajectory_figures` is the one set of figures (and key names) that a SLAM run's summary, the evaluation
commands, reports and benchmarks give for an estimate against its ground truth.

The ATE and RPE definitions follow evo (``evo.core.metrics.APE`` / ``RPE`` with ``translation_part`` and
``rotation_angle_deg``) so that numbers are comparable with ``evo_ape`` / ``evo_rpe``; the segment error
follows ``evaluate_odometry.cpp`` of the KITTI odometry devkit. Poses are ``(M, 4, 4)`` ``T_world_sensor``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from odometry.base.errors import PoseMismatchError
from odometry.base.geometry import cumulative_distance, invert

Alignment = Literal["se3", "sim3", "origin", "none"]
ALIGNMENTS: tuple[str, ...] = ("se3", "sim3", "origin", "none")

#: Segment lengths (metres) and first-frame step of the KITTI odometry devkit.
KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10

#: Fewest associated poses an evaluation accepts (Umeyama needs 3 non-collinear points).
MIN_POSES = 3


@dataclass(frozen=True)
class Association:
    """The pose pairs two trajectories share: ``gt[i]`` and ``est[i]`` were taken at ``stamps[i]``."""

    gt: np.ndarray
    est: np.ndarray
    stamps: np.ndarray | None
    gt_indices: np.ndarray
    est_indices: np.ndarray


def _check_stack(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise PoseMismatchError(f"{name} poses must be an (M, 4, 4) stack, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise PoseMismatchError(f"{name} poses hold NaN or infinite values")
    return poses


def _nearest(stamps: np.ndarray, query: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp the closest of ``stamps`` (ties to the earlier) within ``max_diff``."""
    order = np.argsort(stamps, kind="stable")
    ordered = stamps[order]
    upper = np.clip(np.searchsorted(ordered, query, side="right"), 0, len(ordered) - 1)
    lower = np.clip(upper - 1, 0, len(ordered) - 1)
    diff_up, diff_low = np.abs(ordered[upper] - query), np.abs(query - ordered[lower])
    best = np.where(diff_low <= diff_up, lower, upper)
    ok = np.minimum(diff_low, diff_up) <= max_diff
    return order[best[ok]], np.flatnonzero(ok)


def match_stamps(gt_stamps: np.ndarray, est_stamps: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-stamp association within ``max_diff`` seconds, like ``evo.core.sync.associate_trajectories``.

    Each stamp of the shorter trajectory (the estimate on equal lengths) takes the closest stamp of the
    other; returns (ground-truth indices, estimate indices).
    """
    gt_stamps = np.asarray(gt_stamps, dtype=np.float64)
    est_stamps = np.asarray(est_stamps, dtype=np.float64)
    if len(gt_stamps) < len(est_stamps):
        est_idx, gt_idx = _nearest(est_stamps, gt_stamps, max_diff)
        return gt_idx, est_idx
    return _nearest(gt_stamps, est_stamps, max_diff)


def associate(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    gt_stamps: np.ndarray | None = None,
    est_stamps: np.ndarray | None = None,
    max_diff: float = 0.01,
    min_fraction: float = 0.5,
) -> Association:
    """Pair up two trajectories, by index when no stamps are given and by nearest stamp otherwise.

    Raises `PoseMismatchError` when, without stamps, the lengths differ, or when, with stamps, fewer than
    ``min_fraction`` of the shorter trajectory's poses (or fewer than 3) find a partner within ``max_diff``:
    that means the two files do not describe the same run, or use different clocks.
    """
    gt_poses = _check_stack(gt_poses, "ground-truth")
    est_poses = _check_stack(est_poses, "estimated")
    if (gt_stamps is None) != (est_stamps is None):
        raise PoseMismatchError("stamps are given for only one of the two trajectories")
    if gt_stamps is None:
        if len(gt_poses) != len(est_poses):
            raise PoseMismatchError(
                f"trajectories of different lengths ({len(gt_poses)} ground-truth vs {len(est_poses)} estimated "
                "poses) and no stamps to associate them"
            )
        index = np.arange(len(gt_poses))
        gt_idx, est_idx, stamps = index, index, None
    else:
        for stamps_, poses_, name in ((gt_stamps, gt_poses, "ground-truth"), (est_stamps, est_poses, "estimated")):
            if len(stamps_) != len(poses_):
                raise PoseMismatchError(f"{len(stamps_)} {name} stamps for {len(poses_)} poses")
        gt_idx, est_idx = match_stamps(gt_stamps, est_stamps, max_diff)
        needed = max(MIN_POSES, int(np.ceil(min_fraction * min(len(gt_poses), len(est_poses)))))
        if len(est_idx) < needed:
            raise PoseMismatchError(
                f"only {len(est_idx)} of {len(est_poses)} estimated stamps associate with a ground-truth stamp "
                f"within {max_diff} s (need {needed}); the trajectories do not share a clock"
            )
        stamps = np.asarray(est_stamps, dtype=np.float64)[est_idx]
    if len(gt_idx) < MIN_POSES:
        raise PoseMismatchError(f"{len(gt_idx)} associated poses; at least {MIN_POSES} are needed")
    return Association(gt_poses[gt_idx], est_poses[est_idx], stamps, np.asarray(gt_idx), np.asarray(est_idx))


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` with ``target ~ s R source + t`` (Umeyama 1991) for (M, 3) point sets."""
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    centred_s, centred_t = source - mean_s, target - mean_t
    cov = centred_t.T @ centred_s / len(source)
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise PoseMismatchError("the trajectory is degenerate (all poses on one point or line); cannot align it")
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = np.sum(centred_s**2) / len(source)
    scale = float(np.trace(np.diag(d) @ sign) / variance) if with_scale else 1.0
    return rotation, mean_t - scale * rotation @ mean_s, scale


def align_trajectory(gt: np.ndarray, est: np.ndarray, align: Alignment) -> tuple[np.ndarray, np.ndarray, float]:
    """Move ``est`` onto ``gt``; returns (aligned poses, the 4x4 rigid part applied, scale).

    ``se3``/``sim3``: Umeyama on positions (scale applied to translations first, as evo does); ``origin``:
    ``gt[0] inv(est[0])`` so the first poses coincide; ``none``: unchanged.
    """
    if align not in ALIGNMENTS:
        raise PoseMismatchError(f"unknown alignment {align!r}; expected one of {', '.join(ALIGNMENTS)}")
    transform, scale = np.eye(4), 1.0
    if align in ("se3", "sim3"):
        rotation, translation, scale = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=align == "sim3")
        transform[:3, :3], transform[:3, 3] = rotation, translation
    elif align == "origin":
        transform = gt[0] @ invert(est[0])
    scaled = est.copy()
    scaled[:, :3, 3] *= scale
    return transform @ scaled, transform, scale


def error_statistics(errors: np.ndarray) -> dict[str, float]:
    """rmse, mean, median, std (population, like evo), min and max of an error vector."""
    errors = np.asarray(errors, dtype=np.float64)
    return {
        "rmse": float(np.sqrt(np.mean(errors**2))),
        "mean": float(np.mean(errors)),
        "median": float(np.median(errors)),
        "std": float(np.std(errors)),
        "min": float(np.min(errors)),
        "max": float(np.max(errors)),
    }


def rotation_angles_deg(rotations: np.ndarray) -> np.ndarray:
    """Angle (degrees) of each 3x3 rotation, through the rotation vector (accurate near zero, like evo)."""
    return np.degrees(np.linalg.norm(Rotation.from_matrix(rotations).as_rotvec(), axis=1))


def absolute_errors(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose translation error (m) and rotation error (deg) of already associated and aligned poses."""
    translation = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    rotation = rotation_angles_deg(np.swapaxes(gt[:, :3, :3], 1, 2) @ est[:, :3, :3])
    return translation, rotation


def ate(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    align: Alignment = "se3",
    *,
    gt_stamps: np.ndarray | None = None,
    est_stamps: np.ndarray | None = None,
    max_diff: float = 0.01,
) -> dict[str, float]:
    """Absolute trajectory error after alignment.

    Returns rmse, mean, median, std, min, max (metres, of the position error), ``rotation_rmse_deg``, the
    ``scale`` found (1 except for sim3), the number of ``poses`` compared and the ``align`` used.
    """
    pair = associate(gt_poses, est_poses, gt_stamps, est_stamps, max_diff)
    aligned, _, scale = align_trajectory(pair.gt, pair.est, align)
    translation, rotation = absolute_errors(pair.gt, aligned)
    result: dict = error_statistics(translation)
    result["rotation_rmse_deg"] = float(np.sqrt(np.mean(rotation**2)))
    result.update(scale=scale, poses=len(pair.gt), align=align)
    return result


def delta_pairs(poses: np.ndarray, delta: float, unit: Literal["frames", "m"]) -> list[tuple[int, int]]:
    """Consecutive pose pairs ``delta`` apart, like evo's ``filter_pairs_by_index`` / ``filter_pairs_by_path``."""
    if unit == "frames":
        ids = np.arange(0, len(poses), int(delta))
    elif unit == "m":
        ids, travelled = [0], 0.0
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        for i, step in enumerate(steps, start=1):
            travelled += float(step)
            if travelled >= delta:
                ids.append(i)
                travelled = 0.0
    else:
        raise PoseMismatchError(f"unknown RPE delta unit {unit!r}; expected frames or m")
    return [(int(i), int(j)) for i, j in zip(ids, ids[1:], strict=False)]


def rpe(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    delta: float = 1,
    unit: Literal["frames", "m"] = "frames",
    align: Alignment = "none",
    *,
    pairs_from_reference: bool = False,
    gt_stamps: np.ndarray | None = None,
    est_stamps: np.ndarray | None = None,
    max_diff: float = 0.01,
) -> dict[str, float]:
    """Relative pose error over pose pairs ``delta`` frames or metres apart.

    The error of a pair (i, j) is ``inv(inv(G_i) G_j) inv(E_i) E_j``; the statistics are of its translation
    norm (metres), plus ``rotation_rmse_deg`` and ``rotation_mean_deg``. As in evo the pairs are picked
    along the estimate unless ``pairs_from_reference``. Alignment matters only for its scale (sim3).
    """
    if delta <= 0:
        raise PoseMismatchError(f"RPE delta must be positive, got {delta}")
    pair = associate(gt_poses, est_poses, gt_stamps, est_stamps, max_diff)
    est, _, _ = align_trajectory(pair.gt, pair.est, align)
    gt = pair.gt
    ids = np.asarray(delta_pairs(gt if pairs_from_reference else est, delta, unit), dtype=int).reshape(-1, 2)
    if len(ids) == 0:
        raise PoseMismatchError(f"no pose pair is {delta} {unit} apart: the trajectory is too short for this RPE")
    gt_rel = invert(gt[ids[:, 0]]) @ gt[ids[:, 1]]
    est_rel = invert(est[ids[:, 0]]) @ est[ids[:, 1]]
    error = invert(gt_rel) @ est_rel
    result: dict = error_statistics(np.linalg.norm(error[:, :3, 3], axis=1))
    angles = rotation_angles_deg(error[:, :3, :3])
    result.update(
        rotation_rmse_deg=float(np.sqrt(np.mean(angles**2))),
        rotation_mean_deg=float(np.mean(angles)),
        pairs=len(ids),
        delta=float(delta),
        unit=unit,
    )
    return result


def _devkit_rotation_error(pose_error: np.ndarray) -> np.ndarray:
    # The devkit's acos of the clamped trace, not the rotation vector: keeps the numbers identical to it.
    d = 0.5 * (pose_error[:, 0, 0] + pose_error[:, 1, 1] + pose_error[:, 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def kitti_segments(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = KITTI_STEP_FRAMES,
) -> np.ndarray:
    """Every devkit segment as rows ``(first_frame, length, t_err / length, r_err (rad) / length)``.

    ``calcSequenceErrors``: from every ``step``-th frame, for each length, the segment ends at the first
    frame whose ground-truth travelled distance exceeds the start's by more than the length.
    """
    pair = associate(gt_poses, est_poses)
    gt, est = pair.gt, pair.est
    dist = cumulative_distance(gt)
    rows = []
    for first in range(0, len(gt), step):
        for length in lengths:
            last = int(np.searchsorted(dist, dist[first] + length, side="right"))
            if last >= len(gt):
                continue
            rows.append((first, last, length))
    if not rows:
        return np.zeros((0, 4))
    first, last, length = (np.asarray(col) for col in zip(*rows, strict=True))
    # General matrix inverses, as the devkit does: stored rotations are orthonormal only to ~1e-7, and the
    # acos of the trace magnifies the difference between an inverse and a transpose at small angles.
    inv = np.linalg.inv
    delta_gt = inv(gt[first]) @ gt[last]
    delta_est = inv(est[first]) @ est[last]
    pose_error = inv(delta_est) @ delta_gt
    t_err = np.linalg.norm(pose_error[:, :3, 3], axis=1)
    r_err = _devkit_rotation_error(pose_error)
    return np.column_stack([first, length, t_err / length, r_err / length])


def kitti_segment_error(
    gt_poses: np.ndarray,
    est_poses: np.ndarray,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = KITTI_STEP_FRAMES,
) -> dict:
    """KITTI devkit relative error: mean over all segments of translation % and rotation deg per 100 m.

    Returns ``t_pct``, ``r_deg_per_100m``, the number of ``segments`` and a ``per_length`` dict
    ``{length: {"t_pct", "r_deg_per_100m", "segments"}}``. Trajectories shorter than 100 m have no segment:
    their figures are NaN (the devkit skips them too).
    """
    segments = kitti_segments(gt_poses, est_poses, lengths, step)
    per_length = {}
    for length in lengths:
        chosen = segments[segments[:, 1] == length]
        per_length[float(length)] = _segment_summary(chosen)
    return {**_segment_summary(segments), "per_length": per_length}


def _segment_summary(segments: np.ndarray) -> dict:
    if len(segments) == 0:
        return {"t_pct": float("nan"), "r_deg_per_100m": float("nan"), "segments": 0}
    return {
        "t_pct": float(np.mean(segments[:, 2]) * 100.0),
        "r_deg_per_100m": float(np.degrees(np.mean(segments[:, 3])) * 100.0),
        "segments": len(segments),
    }


def trajectory_figures(gt_poses: np.ndarray, est_poses: np.ndarray, align: Alignment = "se3") -> dict:
    """ATE after ``align`` and the KITTI segment error of poses associated by index (same frame count).

    Keys: ``ate_rmse_m``, ``ate_mean_m``, ``ate_median_m``, ``ate_max_m``, ``ate_rotation_rmse_deg``,
    ``kitti_t_pct``, ``kitti_r_deg_per_100m`` (NaN below 100 m of path) and ``kitti_segments``. Raises
    `PoseMismatchError` for trajectories that cannot be compared (lengths, too few poses, degenerate path).
    """
    ate_result = ate(gt_poses, est_poses, align)
    kitti = kitti_segment_error(gt_poses, est_poses)
    return {
        "ate_rmse_m": ate_result["rmse"],
        "ate_mean_m": ate_result["mean"],
        "ate_median_m": ate_result["median"],
        "ate_max_m": ate_result["max"],
        "ate_rotation_rmse_deg": ate_result["rotation_rmse_deg"],
        "kitti_t_pct": kitti["t_pct"],
        "kitti_r_deg_per_100m": kitti["r_deg_per_100m"],
        "kitti_segments": kitti["segments"],
    }


__all__ = [
    "ALIGNMENTS",
    "KITTI_LENGTHS",
    "Alignment",
    "Association",
    "align_trajectory",
    "associate",
    "ate",
    "kitti_segment_error",
    "kitti_segments",
    "match_stamps",
    "rpe",
    "trajectory_figures",
    "umeyama",
]
