"""SE(3) helpers and trajectory file formats shared by readers, pose graph and evaluation.

Poses are 4x4 float64 ``T_world_sensor`` matrices; stacks of poses are ``(M, 4, 4)`` arrays. A leaf
module (numpy and scipy only) so that every layer can use it.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from loopclosure.errors import FileFormatError, PoseMismatchError, StampError
from loopclosure.files import numbered_lines, read_text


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
    clamped = np.clip(query, stamps[0], stamps[-1])
    slerp = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.repeat(np.eye(4)[None], len(query), axis=0)
    out[:, :3, :3] = slerp(clamped).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(clamped, stamps, poses[:, axis, 3])
    return out


def check_stamps(stamps: np.ndarray, path: str | os.PathLike[str], where: Callable[[int], str]) -> np.ndarray:
    """Frame stamps must be finite and strictly increasing: SLAM interpolates poses over them and orders
    keyframes by them. The error names ``path`` and ``where(k)`` (the line, or the frame and its file) of the
    first bad stamp, so the user can fix it before a run rather than after."""
    stamps = np.asarray(stamps, dtype=np.float64)
    finite = np.isfinite(stamps)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise StampError(f"{where(k)}: stamp {float(stamps[k])} is not a finite number", path=path)
    steps = np.diff(stamps)
    if (steps <= 0).any():
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        kind = "equals" if steps[k - 1] == 0 else "is earlier than"
        stamp, before = float(stamps[k]), float(stamps[k - 1])
        raise StampError(
            f"{where(k)}: stamp {stamp!r} {kind} the one before it ({before!r}): frame stamps must strictly increase",
            path=path,
        )
    return stamps


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w") -> Iterator:
    """Write to a temporary file beside ``path`` and rename it into place when the block succeeds.

    An interrupted run never leaves a half-written output: either the old file or the new one exists.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    # mkstemp creates 0600 files; outputs get the permissions of an ordinary open() under the user's umask.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read_rows(path: Path, columns: int) -> tuple[np.ndarray, list[int]]:
    """(values, line number of each row)."""
    rows, numbers = [], []
    for line_no, text in _data_lines(path):
        parts = text.replace(",", " ").split()
        if len(parts) != columns:
            raise FileFormatError(f"line {line_no} has {len(parts)} values, expected {columns}", path=path)
        try:
            values = [float(v) for v in parts]
        except ValueError as err:
            raise FileFormatError(f"line {line_no} is not numeric: {err}", path=path) from None
        if not all(np.isfinite(values)):
            raise FileFormatError(f"line {line_no} holds NaN or infinite values", path=path)
        rows.append(values)
        numbers.append(line_no)
    if not rows:
        raise FileFormatError("trajectory file holds no pose", path=path)
    return np.asarray(rows, dtype=np.float64), numbers


def _data_lines(path: Path) -> list[tuple[int, str]]:
    if not path.is_file():
        raise FileFormatError("trajectory file does not exist", path=path)
    return numbered_lines(read_text(path, "trajectory file"))


def _check_rotations(rotations: np.ndarray, path: Path) -> None:
    """A pose's rotation must be orthonormal with determinant 1 (to 1e-3: files hold 6-9 digits)."""
    error = np.abs(rotations @ np.swapaxes(rotations, -1, -2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((error > 1e-3) | (np.linalg.det(rotations) < 0))
    if len(bad):
        raise FileFormatError(f"pose {bad[0] + 1} (of {len(rotations)}) does not hold a rotation matrix", path=path)


def read_kitti_poses(path: str | os.PathLike[str]) -> np.ndarray:
    """KITTI pose file: one 3x4 row-major matrix (12 values) per line."""
    values, _ = _read_rows(Path(path), 12)
    poses = np.repeat(np.eye(4)[None], len(values), axis=0)
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    _check_rotations(poses[:, :3, :3], Path(path))
    return poses


def read_tum_poses(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory file: ``stamp tx ty tz qx qy qz qw`` per line, stamps strictly increasing. Returns
    (stamps, poses)."""
    values, numbers = _read_rows(Path(path), 8)
    check_stamps(values[:, 0], path, lambda k: f"line {numbers[k]}")
    norms = np.linalg.norm(values[:, 4:8], axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-2)
    if len(bad):
        raise FileFormatError(
            f"pose {bad[0] + 1} (of {len(values)}) has a quaternion of norm {norms[bad[0]]:.6g}, not 1", path=path
        )
    poses = np.repeat(np.eye(4)[None], len(values), axis=0)
    poses[:, :3, :3] = Rotation.from_quat(values[:, 4:8]).as_matrix()
    poses[:, :3, 3] = values[:, 1:4]
    return values[:, 0], poses


def write_kitti_poses(path: str | os.PathLike[str], poses: np.ndarray) -> None:
    with atomic_write(path) as handle:
        np.savetxt(handle, poses[:, :3, :4].reshape(-1, 12), fmt="%.17g")


def write_tum_poses(path: str | os.PathLike[str], stamps: np.ndarray, poses: np.ndarray) -> None:
    if len(stamps) != len(poses):
        raise PoseMismatchError(f"{len(stamps)} stamps for {len(poses)} poses", path=path)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    rows = np.column_stack([stamps, poses[:, :3, 3], quat])
    with atomic_write(path) as handle:
        np.savetxt(handle, rows, fmt="%.17g")


def read_trajectory(path: str | os.PathLike[str], fmt: str = "auto") -> tuple[np.ndarray | None, np.ndarray]:
    """Read a KITTI or TUM trajectory; ``fmt='auto'`` decides by the number of columns."""
    if fmt == "auto":
        first = _first_data_line(Path(path))
        fmt = "kitti" if len(first.replace(",", " ").split()) == 12 else "tum"
    if fmt == "kitti":
        return None, read_kitti_poses(path)
    if fmt == "tum":
        return read_tum_poses(path)
    raise FileFormatError(f"unknown trajectory format {fmt!r} (expected kitti or tum)", path=path)


def _first_data_line(path: Path) -> str:
    lines = _data_lines(path)
    if not lines:
        raise FileFormatError("trajectory file holds no pose", path=path)
    return lines[0][1]
