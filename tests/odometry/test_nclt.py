import struct
from pathlib import Path

import numpy as np
import pytest

from odometry.base.errors import ConfigError
from odometry.datasets import open_sequence
from odometry.datasets.nclt import body_to_velodyne

REAL_SCAN = "nclt/2012-01-15/velodyne_sync/1326652795280148.bin"


def _decode_with_struct(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The NCLT devkit's read_vel_sync.py way: struct-unpack <HHHBB records."""
    raw = path.read_bytes()
    rows = [struct.unpack_from("<HHHBB", raw, k) for k in range(0, len(raw), 8)]
    table = np.asarray(rows, dtype=np.float64)
    return table[:, :3] * 0.005 - 100.0, table[:, 3], table[:, 4]


def test_real_scan_loads_z_up(test_data: Path):
    sequence = open_sequence(f"nclt:{test_data / 'nclt' / '2012-01-15'}")
    assert len(sequence) == 1 and sequence.gt_poses is None
    frame = sequence[0]
    assert len(frame) == 23_546
    assert frame.intensity.min() == 55 and frame.intensity.max() == 255
    assert frame.stamp == pytest.approx(1326652795.280148, abs=1e-6)

    xyz, intensity, laser = _decode_with_struct(test_data / REAL_SCAN)
    # z-down -> z-up is a 180 degree turn about x: x kept, y and z negated; the origin moves to the optical
    # centre, 1.03 m up in the z-up frame.
    np.testing.assert_allclose(frame.points, xyz * [1.0, -1.0, -1.0] - [0.0, 0.0, 1.03], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(frame.intensity, intensity)
    np.testing.assert_array_equal(frame.ring, laser)

    z = frame.points[:, 2]
    # Ground lies a little below the sensor; trees and buildings reach far above it. In NCLT's raw
    # z-down frame the same scan has its far tail below, metres under any plausible ground.
    assert -3.0 < np.percentile(z, 1) < -0.5
    assert np.percentile(z, 99) > 5.0
    # The median of the lowest 5 % of points lies about 2 m below the optical centre (-2.075 m here; -1.045 m
    # below the file's origin). The 5th percentile itself is -1.84 m: this scan's ground returns are few.
    assert -2.5 < np.median(np.sort(z)[: len(z) // 20]) < -1.8
    # Beams aiming at the sky return few points: in the z-up frame most points of the laser with the
    # fewest returns lie above the horizon.
    sparse_laser = np.bincount(laser.astype(int)).argmin()
    assert np.median(frame.points[laser == sparse_laser, 2]) > 0


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ssc(x, y, z, roll, pitch, yaw):
    pose = np.eye(4)
    pose[:3, :3] = _rz(yaw) @ _ry(pitch) @ _rx(roll)
    pose[:3, 3] = [x, y, z]
    return pose


def _write_date(root: Path, scan_utimes: list[int], gt_rows: list[list[float]]) -> Path:
    date = root / "2013-04-05"
    (date / "velodyne_sync").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for utime in scan_utimes:
        records = np.zeros(50, dtype=[("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
        for axis in "xyz":
            records[axis] = rng.integers(15000, 25000, 50)
        records["i"] = rng.integers(0, 256, 50)
        records["l"] = rng.integers(0, 32, 50)
        records.tofile(date / "velodyne_sync" / f"{utime}.bin")
    gt_dir = root / "ground_truth"
    gt_dir.mkdir()
    lines = [",".join("NaN" if np.isnan(v) else repr(v) for v in row) for row in gt_rows]
    (gt_dir / "groundtruth_2013-04-05.csv").write_text("\n".join(lines) + "\n")
    return date


def test_groundtruth_is_interpolated_in_se3(tmp_path: Path):
    t0 = 1_365_000_000_000_000
    gt_rows = [
        [t0 - 100_000] + [np.nan] * 6,  # NCLT files start with NaN rows: dropped
        [t0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [t0 + 1_000_000, 2.0, -4.0, 0.5, 0.2, -0.1, 1.0],
        [t0 + 2_000_000, 4.0, -4.0, 0.5, 0.2, -0.1, 1.0],
    ]
    # One scan before the ground truth starts, two at midpoints, one past the end.
    scans = [t0 - 50_000, t0 + 500_000, t0 + 1_500_000, t0 + 2_500_000]
    date = _write_date(tmp_path, scans, gt_rows)

    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    # The reader's lidar frame: z-up (flipped) at the optical centre, 1.03 m along the file's -z.
    file_lidar = flip.copy()
    file_lidar[2, 3] = -1.03
    t_bv = _ssc(0.002, -0.004, -0.957, *np.radians([0.807, 0.166, -90.703]))
    np.testing.assert_allclose(body_to_velodyne(), t_bv, atol=1e-12)

    # Hand computation at the midpoints. First half: identity -> (roll 0.2, pitch -0.1, yaw 1.0); the
    # midpoint rotation is the half angle about the same axis (the rotation's own square root).
    end = _ssc(2.0, -4.0, 0.5, 0.2, -0.1, 1.0)
    w, v = np.linalg.eig(end[:3, :3])
    axis = np.real(v[:, np.argmin(np.abs(w - 1))])
    angle = np.arccos((np.trace(end[:3, :3]) - 1) / 2)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    half = np.eye(3) + np.sin(angle / 2) * k + (1 - np.cos(angle / 2)) * k @ k
    if not np.allclose(half @ half, end[:3, :3], atol=1e-9):  # the axis sign came out flipped
        half = half.T
    mid1 = np.eye(4)
    mid1[:3, :3], mid1[:3, 3] = half, [1.0, -2.0, 0.25]
    mid2 = _ssc(3.0, -4.0, 0.5, 0.2, -0.1, 1.0)  # same rotation at both ends: only translation moves
    expected = [flip @ body @ t_bv @ file_lidar for body in (mid1, mid2)]

    dropped = open_sequence(f"nclt:{date}")
    assert len(dropped) == 2
    np.testing.assert_allclose(dropped.stamps, (np.array(scans[1:3]) * 1e-6), rtol=0, atol=1e-6)
    np.testing.assert_allclose(dropped.gt_poses, expected, atol=1e-9)
    np.testing.assert_allclose(dropped[1].gt_pose, expected[1], atol=1e-9)

    kept = open_sequence(f"nclt:{tmp_path}?date=2013-04-05&outside=keep")
    assert len(kept) == 4 and kept.gt_poses is None
    assert kept[0].gt_pose is None and kept[3].gt_pose is None
    np.testing.assert_allclose(kept[1].gt_pose, expected[0], atol=1e-9)
    np.testing.assert_array_equal(kept.gt_valid, [False, True, True, False])

    # The calibration can be overridden (e.g. yaw 0 for tools that hold velodyne_sync is pre-rotated).
    no_yaw = open_sequence(f"nclt:{date}?calib=0.002,-0.004,-0.957,0.807,0.166,0")
    t_bv0 = _ssc(0.002, -0.004, -0.957, *np.radians([0.807, 0.166, 0.0]))
    np.testing.assert_allclose(no_yaw.gt_poses[0], flip @ mid1 @ t_bv0 @ file_lidar, atol=1e-9)
    with pytest.raises(ConfigError, match="calib="):
        open_sequence(f"nclt:{date}?calib=1,2,3")


def test_synthetic_scan_bytes_read_back(tmp_path: Path):
    date = tmp_path / "2012-02-02"
    (date / "velodyne_sync").mkdir(parents=True)
    raw = [(20000, 20200, 19800, 17, 3), (0, 65535, 20000, 255, 31)]
    (date / "velodyne_sync" / "1328000000000000.bin").write_bytes(b"".join(struct.pack("<HHHBB", *r) for r in raw))
    frame = open_sequence(f"nclt:{date}")[0]
    # x, -y, -z of the decoded metres, then 1.03 m down to the optical centre's height.
    np.testing.assert_allclose(frame.points, [[0.0, -1.0, -0.03], [-100.0, -227.675, -1.03]], atol=1e-9)
    np.testing.assert_array_equal(frame.intensity, [17, 255])
    np.testing.assert_array_equal(frame.ring, [3, 31])
