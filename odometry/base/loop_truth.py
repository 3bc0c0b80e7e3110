"""When a loop closure is true: the one definition every summary, evaluation command, report and benchmark uses.

A loop constraint claims ``T_match_query``, the query's sensor pose in the match's sensor frame. It is **true**
when that relative pose agrees with the ground truth's, ``inv(T_world_match) @ T_world_query``: the error
``inv(T_truth) @ T_claimed`` moves by at most `TRUE_LOOP_TRANSLATION_M` and turns by at most
`TRUE_LOOP_ROTATION_DEG`. How far apart the two poses are plays no part: a loop between the opposite lanes of
a road, 6 m apart and turned 180 deg, is true when its relative pose is right, and a loop between poses 1 m
apart is false when its relative pose is wrong. (Which revisits a run should have closed, and so which count
as missed, is a separate question, answered by a revisit radius in ``eval``.)

The default thresholds, 1 m and 5 deg: a loop that ICP verification got right is off by centimetres and a
fraction of a degree, while a wrong one (the yaw hypothesis of the wrong side, a slide along a corridor,
another place that looks alike) is off by metres or tens of degrees; between the two is room for the error
of a real ground truth (GPS/INS). 3D-registration benchmarks on KITTI count a registration as successful at
2 m and 5 deg (FCGF, D3Feat); the translation is halved here because the pose graph trusts a loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odometry.base.errors import PoseMismatchError
from odometry.base.geometry import invert, rotation_angle

#: A loop whose relative pose is off the ground truth's by more than this (metres) is false.
TRUE_LOOP_TRANSLATION_M = 1.0
#: ... or turned by more than this (degrees).
TRUE_LOOP_ROTATION_DEG = 5.0


@dataclass(frozen=True)
class LoopTruth:
    """Per loop: how far its relative pose is from the ground truth's, and whether it is true.

    Attributes:
        translation_error_m: (K,) translation of ``inv(T_truth) @ T_claimed``.
        rotation_error_deg: (K,) its rotation angle.
        gt_distance_m: (K,) how far apart the two poses are (ground truth): context, not a criterion.
        true: (K,) both errors within the thresholds.
        translation_m, rotation_deg: the thresholds used.
    """

    translation_error_m: np.ndarray
    rotation_error_deg: np.ndarray
    gt_distance_m: np.ndarray
    true: np.ndarray
    translation_m: float
    rotation_deg: float

    def __len__(self) -> int:
        return len(self.true)

    @property
    def false_count(self) -> int:
        return int(np.count_nonzero(~self.true))

    def thresholds(self) -> dict[str, float]:
        return {"translation_m": self.translation_m, "rotation_deg": self.rotation_deg}


def loop_truth(
    gt_poses: np.ndarray,
    query_frames: np.ndarray,
    match_frames: np.ndarray,
    relative_poses: np.ndarray,
    translation_m: float = TRUE_LOOP_TRANSLATION_M,
    rotation_deg: float = TRUE_LOOP_ROTATION_DEG,
) -> LoopTruth:
    """Judge K loops ``T_match_query`` (``relative_poses``, (K, 4, 4)) between frames ``query_frames`` and
    ``match_frames`` against ``gt_poses``, the (M, 4, 4) ground truth by frame in the sensor frame of the run.

    Raises `PoseMismatchError` for a frame outside the ground truth, mismatched lengths, non-finite values
    or thresholds that are not positive.
    """
    if not (translation_m > 0 and rotation_deg > 0):
        raise PoseMismatchError(f"loop-truth thresholds must be positive, got {translation_m} m and {rotation_deg} deg")
    gt = np.asarray(gt_poses, dtype=np.float64)
    query = np.asarray(query_frames, dtype=np.int64).reshape(-1)
    match = np.asarray(match_frames, dtype=np.int64).reshape(-1)
    claimed = np.asarray(relative_poses, dtype=np.float64).reshape(-1, 4, 4)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise PoseMismatchError(f"ground-truth poses must be an (M, 4, 4) stack, got shape {gt.shape}")
    if not (len(query) == len(match) == len(claimed)):
        raise PoseMismatchError(f"{len(query)} query frames, {len(match)} match frames, {len(claimed)} relative poses")
    frames = np.concatenate([query, match])
    if len(frames) and (frames.min() < 0 or frames.max() >= len(gt)):
        bad = frames.max() if frames.max() >= len(gt) else frames.min()
        raise PoseMismatchError(f"a loop names frame {bad}, but the ground truth has {len(gt)} poses")
    if not (np.all(np.isfinite(claimed)) and np.all(np.isfinite(gt[frames]))):
        raise PoseMismatchError("loop or ground-truth poses hold NaN or infinite values")
    truth = invert(gt[match]) @ gt[query]
    error = invert(truth) @ claimed
    translation = np.linalg.norm(error[:, :3, 3], axis=1)
    rotation = np.degrees(rotation_angle(error)) if len(error) else np.zeros(0)
    return LoopTruth(
        translation_error_m=translation,
        rotation_error_deg=rotation,
        gt_distance_m=np.linalg.norm(truth[:, :3, 3], axis=1),
        true=(translation <= translation_m) & (rotation <= rotation_deg),
        translation_m=float(translation_m),
        rotation_deg=float(rotation_deg),
    )


__all__ = ["TRUE_LOOP_ROTATION_DEG", "TRUE_LOOP_TRANSLATION_M", "LoopTruth", "loop_truth"]
