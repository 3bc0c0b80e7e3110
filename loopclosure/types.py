"""The two records the loop-closure core passes around: keyframes in, loop constraints out.

Poses are 4x4 float64 ``T_world_sensor``; information matrices are 6x6 in GTSAM's tangent order
(rotation first, then translation), expressed in the tangent space of the relative pose (right perturbation
``T * Exp(xi)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Keyframe:
    """One keyframe of the map.

    Attributes:
        id: the caller's keyframe id (unique within a map).
        frame_index: index of the scan in its sequence (equal to ``id`` when the caller has no other).
        stamp: seconds; NaN when the caller gave none (then only the travelled-distance window applies).
        pose: (4, 4) odometry pose ``T_world_sensor`` as the caller gave it (the optimised pose lives in the
            pose graph, see ``LoopCloser.optimized_poses``).
        points: (N, 3) scan in the sensor frame kept for the descriptor, or None once it is no longer kept.
        intensity: (N,) intensity aligned with ``points``, or None.
        cloud: (M, 3) float32 the scan voxel-downsampled once (``Verifier.downsample``: voxel centroids) in the
            sensor frame: what ICP verification registers, the map file stores and a SLAM run's map is made of.
        descriptor: the place descriptor vector, or None when the scan could not be described (empty, all
            returns out of range): such a keyframe stays in the pose graph but is never a loop candidate.
        travelled: odometry distance (metres) travelled from the first keyframe of its session to this one.
        session: which recording session the keyframe comes from (0, then 1, 2... for maps merged in).
        cloud_intensity: (M,) float32 mean intensity of the scan's points in each voxel of ``cloud``, or None
            (no intensity given, or a keyframe read back from a map file, which stores geometry only).
        up: (3,) the up direction its scan measured in the sensor frame (`loopclosure.gravity`), or None;
            up_covariance: (3, 3) the covariance (rad^2) of its tilt.
    """

    id: int
    frame_index: int
    stamp: float
    pose: np.ndarray
    points: np.ndarray | None
    intensity: np.ndarray | None
    cloud: np.ndarray
    descriptor: np.ndarray | None
    travelled: float = 0.0
    session: int = 0
    cloud_intensity: np.ndarray | None = None
    up: np.ndarray | None = None
    up_covariance: np.ndarray | None = None


@dataclass
class LoopConstraint:
    """A loop candidate after verification, accepted or not.

    Attributes:
        query_id: the new keyframe (ICP source).
        match_id: the earlier keyframe it was matched to (ICP target).
        relative_pose: (4, 4) ``T_match_query``, the query sensor frame in the match sensor frame.
        information: (6, 6) information matrix of ``relative_pose``, rotation first (GTSAM order); derived
            from the GICP Hessian of the final fit; zeros for a rejected constraint that never registered.
        descriptor_distance: the descriptor's distance between query and match (lower is more similar).
        rmse: RMSE (metres) of the inlier query points' point-to-plane distances to the match cloud after the
            fine registration pass (lower is better); NaN when registration never ran.
        inlier_ratio: share of the query's downsampled points within the inlier distance of the match cloud.
        yaw_init: the yaw (radians) of the initial hypothesis whose registration won.
        accepted: True when the constraint passed verification and the pose graph kept it.
        reason: ``"accepted"``, or why it was rejected (``"too few points"``, ``"not converged"``,
            ``"low overlap ..."``, ``"high rmse ..."``, ``"inconsistent"``).
        num_inliers: number of inlier query points behind ``inlier_ratio``.
    """

    query_id: int
    match_id: int
    relative_pose: np.ndarray
    information: np.ndarray
    descriptor_distance: float
    rmse: float
    inlier_ratio: float
    yaw_init: float
    accepted: bool
    reason: str
    num_inliers: int = 0
