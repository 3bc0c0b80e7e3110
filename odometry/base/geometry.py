"""SE(3) helpers shared by readers, front end, pose graph and evaluation.

Poses are 4x4 float64 ``T_world_sensor`` matrices; stacks of poses are ``(M, 4, 4)`` arrays.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from odometry.base.errors import PoseMismatchError


def make_pose(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    if translation is not None:
        pose[:3, 3] = translation
    return pose


def yaw_pose(yaw: float, translation: np.ndarray | None = None) -> np.ndarray:
    """A pose rotated by ``yaw`` radians about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return make_pose(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), translation)


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of one rigid transform or of a stack of them."""
    rot = pose[..., :3, :3]
    inv = np.zeros_like(pose)
    inv[..., :3, :3] = np.swapaxes(rot, -1, -2)
    inv[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, pose[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def relative(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """``T_a_b``: pose b expressed in frame a."""
    return invert(pose_a) @ pose_b


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def point_ranges(points: np.ndarray) -> np.ndarray:
    """(N,) distance of each (N, 3) point from the origin: ``np.linalg.norm(points, axis=1)`` bit for bit (the
    same squares summed in the same order), without its per-row reduction (on a 120k-point scan 3 ms, not 15)."""
    squares = np.square(points)
    return np.sqrt(squares[:, 0] + squares[:, 1] + squares[:, 2])


def rotation_angle(pose: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of one pose or a stack of poses."""
    trace = np.trace(pose[..., :3, :3], axis1=-2, axis2=-1)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def path_length(poses: np.ndarray) -> float:
    if len(poses) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def cumulative_distance(poses: np.ndarray) -> np.ndarray:
    """Travelled distance at each pose, starting at 0."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) if len(poses) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(steps)])


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """SE(3) interpolation of ``poses`` taken at ``stamps`` to the ``query`` stamps.

    Rotation by slerp, translation linearly, between the two bracketing poses; queries outside the stamp
    range are clamped to the end poses (no extrapolation).
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    if len(stamps) != len(poses):
        raise PoseMismatchError(f"{len(stamps)} stamps for {len(poses)} poses")
    if len(stamps) == 0:
        raise PoseMismatchError("cannot interpolate an empty trajectory")
    if len(stamps) == 1:
        return np.repeat(poses[:1], len(query), axis=0)
    if np.any(np.diff(stamps) <= 0):
        raise PoseMismatchError("trajectory stamps are not strictly increasing")
    if len(query) == 0:
        return np.zeros((0, 4, 4))
    clamped = np.clip(query, stamps[0], stamps[-1])
    # Only the poses that bracket a query take part: a sweep's few stamps on a long recorded trajectory would
    # otherwise convert every rotation of it (20 ms per sweep on KITTI 00's 4,541 poses), for the same result.
    lo = min(max(int(np.searchsorted(stamps, clamped.min(), side="right")) - 1, 0), len(stamps) - 2)
    hi = min(max(int(np.searchsorted(stamps, clamped.max(), side="left")) + 1, lo + 2), len(stamps))
    stamps, poses = stamps[lo:hi], poses[lo:hi]
    slerp = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.repeat(np.eye(4)[None], len(query), axis=0)
    out[:, :3, :3] = slerp(clamped).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(clamped, stamps, poses[:, axis, 3])
    return out
