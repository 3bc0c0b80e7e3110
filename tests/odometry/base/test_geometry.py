from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from odometry.base.errors import FileFormatError, PoseMismatchError
from odometry.base.files import atomic_write
from odometry.base.geometry import interpolate_poses, invert, make_pose, relative, rotation_angle, yaw_pose
from odometry.base.pose_files import (
    read_kitti_poses,
    read_trajectory,
    read_tum_poses,
    write_kitti_poses,
    write_tum_poses,
)


def _random_poses(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(count, random_state=seed).as_matrix()
    return np.stack([make_pose(r, t) for r, t in zip(rotations, rng.normal(size=(count, 3)) * 100, strict=True)])


def _rx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_interpolation_at_midpoints_by_hand():
    # 0 -> 1: yaw 0 -> 0.8 rad and (0,0,0) -> (2,4,-6); 1 -> 2: a further roll of 0.6 rad, no translation.
    start, middle = np.eye(4), yaw_pose(0.8, np.array([2.0, 4.0, -6.0]))
    end = middle @ make_pose(_rx(0.6))
    stamps = np.array([10.0, 11.0, 13.0])
    out = interpolate_poses(stamps, np.stack([start, middle, end]), np.array([10.5, 12.0, 10.25, 10.0, 13.0]))
    np.testing.assert_allclose(out[0], yaw_pose(0.4, np.array([1.0, 2.0, -3.0])), atol=1e-12)
    # Half-way between middle and end: the roll is halved, applied in the body frame of `middle`.
    np.testing.assert_allclose(out[1], middle @ make_pose(_rx(0.3)), atol=1e-12)
    np.testing.assert_allclose(out[2], yaw_pose(0.2, np.array([0.5, 1.0, -1.5])), atol=1e-12)
    np.testing.assert_allclose(out[3], start, atol=1e-12)
    np.testing.assert_allclose(out[4], end, atol=1e-12)


def test_interpolation_clamps_and_validates():
    poses = np.stack([np.eye(4), yaw_pose(0.5, np.array([1.0, 0, 0]))])
    out = interpolate_poses([0.0, 1.0], poses, [-5.0, 7.0])
    np.testing.assert_allclose(out, poses, atol=1e-12)
    with pytest.raises(PoseMismatchError, match="not strictly increasing"):
        interpolate_poses([0.0, 0.0], poses, [0.5])
    with pytest.raises(PoseMismatchError, match="3 stamps for 2 poses"):
        interpolate_poses([0.0, 1.0, 2.0], poses, [0.5])


def test_interpolation_of_a_few_stamps_on_a_long_trajectory_matches_the_whole_slerp():
    # The function interpolates between the bracketing poses only; scipy's slerp over every pose is the reference.
    rng = np.random.default_rng(5)
    poses = _random_poses(400)
    stamps = np.cumsum(rng.uniform(0.05, 0.2, 400))
    for query in (rng.uniform(stamps[0] - 1, stamps[-1] + 1, 7), stamps[[3, 4]], stamps[[0]], stamps[[-1]], [50.0]):
        query = np.asarray(query)
        clamped = np.clip(query, stamps[0], stamps[-1])
        expected = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))(clamped).as_matrix()
        out = interpolate_poses(stamps, poses, query)
        np.testing.assert_allclose(out[:, :3, :3], expected, atol=1e-12)
        for axis in range(3):
            np.testing.assert_allclose(out[:, axis, 3], np.interp(clamped, stamps, poses[:, axis, 3]), atol=1e-12)
    assert interpolate_poses(stamps, poses, np.zeros(0)).shape == (0, 4, 4)


def test_kitti_round_trip_full_precision(tmp_path: Path):
    poses = _random_poses(20)
    write_kitti_poses(tmp_path / "p.txt", poses)
    np.testing.assert_array_equal(read_kitti_poses(tmp_path / "p.txt"), poses)
    stamps, again = read_trajectory(tmp_path / "p.txt")
    assert stamps is None
    np.testing.assert_array_equal(again, poses)


def test_tum_round_trip_full_precision(tmp_path: Path):
    poses = _random_poses(20, seed=1)
    stamps = 1_317_384_506.40465 + np.arange(20) * 0.1036
    write_tum_poses(tmp_path / "t.txt", stamps, poses)
    read_stamps, read = read_tum_poses(tmp_path / "t.txt")
    np.testing.assert_array_equal(read_stamps, stamps)
    np.testing.assert_array_equal(read[:, :3, 3], poses[:, :3, 3])
    # Rotations go through a quaternion: equal to float64 rounding.
    np.testing.assert_allclose(read[:, :3, :3], poses[:, :3, :3], rtol=0, atol=1e-15)
    auto_stamps, _ = read_trajectory(tmp_path / "t.txt")
    np.testing.assert_array_equal(auto_stamps, stamps)


def test_trajectory_file_errors(tmp_path: Path):
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(FileFormatError, match="line 1 has 3 values, expected 12"):
        read_kitti_poses(tmp_path / "bad.txt")
    with pytest.raises(PoseMismatchError):
        write_tum_poses(tmp_path / "x.txt", np.zeros(2), _random_poses(3))


def test_atomic_write_keeps_the_old_file_when_the_block_raises(tmp_path: Path):
    path = tmp_path / "poses.txt"
    path.write_text("old content\n")
    with pytest.raises(RuntimeError, match="interrupted"):
        with atomic_write(path) as handle:
            handle.write("half of the new")
            handle.flush()
            raise RuntimeError("interrupted")
    assert path.read_text() == "old content\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.txt"]  # no temporary file left behind
    with atomic_write(path) as handle:
        handle.write("new\n")
    assert path.read_text() == "new\n"


def test_atomic_write_gives_the_permissions_of_a_plain_open(tmp_path: Path):
    import os
    import stat

    umask = os.umask(0o022)
    try:
        with atomic_write(tmp_path / "poses.txt") as handle:
            handle.write("x\n")
        with open(tmp_path / "plain.txt", "w") as handle:
            handle.write("x\n")
    finally:
        os.umask(umask)
    mode = stat.S_IMODE((tmp_path / "poses.txt").stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode) == 0o644


def test_invert_and_relative():
    poses = _random_poses(5, seed=2)
    np.testing.assert_allclose(invert(poses) @ poses, np.repeat(np.eye(4)[None], 5, axis=0), atol=1e-12)
    np.testing.assert_allclose(invert(poses[1]), np.linalg.inv(poses[1]), atol=1e-12)
    np.testing.assert_allclose(poses[0] @ relative(poses[0], poses[3]), poses[3], atol=1e-9)
    assert rotation_angle(yaw_pose(0.3)) == pytest.approx(0.3)


def test_point_ranges_are_numpys_norms_bit_for_bit():
    from odometry.base.geometry import point_ranges

    rng = np.random.default_rng(3)
    points = np.vstack([rng.normal(0.0, 30.0, (5000, 3)), rng.uniform(-1e-3, 1e-3, (100, 3)), np.zeros((1, 3))])
    np.testing.assert_array_equal(point_ranges(points), np.linalg.norm(points, axis=1))
