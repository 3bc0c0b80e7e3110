"""Trajectory files, KITTI (a 3x4 row-major matrix per line) and TUM (``stamp tx ty tz qx qy qz qw``), and the
rule every frame stamp follows (`check_stamps`).

Written at full precision (``%.17g``) and atomically; read with a `FileFormatError` (or `StampError`) naming the
file and the line.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from odometry.base.errors import FileFormatError, PoseMismatchError, StampError
from odometry.base.files import atomic_write, numbered_lines, read_text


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
