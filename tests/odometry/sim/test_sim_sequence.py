"""Scenarios as sequences: determinism, per-point times, motion distortion, revisits, sessions, trajectories,
and the errors bad URIs get."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from odometry.base.errors import ConfigError, DataError
from odometry.base.geometry import transform_points
from odometry.base.pose_files import read_kitti_poses, write_tum_poses
from odometry.datasets import open_sequence
from odometry.sim import open_sessions
from odometry.sim.plots import revisit_pairs
from odometry.sim.sequence import _SCENES


def test_same_seed_gives_identical_scans(short_vlp16, short_uri):
    first = short_vlp16[5]
    _SCENES.clear()  # rebuild the world from scratch
    again = open_sequence(short_uri)[5]
    np.testing.assert_array_equal(first.points, again.points)
    np.testing.assert_array_equal(first.intensity, again.intensity)
    np.testing.assert_array_equal(short_vlp16.gt_poses, open_sequence(short_uri).gt_poses)


def test_different_seed_gives_a_different_world(short_vlp16, short_uri):
    other = open_sequence(short_uri.replace("seed=3", "seed=4"))
    assert other.plan.world_key != short_vlp16.plan.world_key
    a, b = short_vlp16[0], other[0]
    assert len(a) != len(b) or not np.allclose(a.points, b.points)


def test_per_point_times_increase_across_the_sweep(short_vlp16):
    frame = short_vlp16[3]
    sweep = 1.0 / short_vlp16.sensor.rate_hz
    assert np.all(np.diff(frame.times) >= 0)
    assert frame.times.min() >= 0 and frame.times.max() < sweep
    assert frame.times.max() - frame.times.min() > 0.9 * sweep
    np.testing.assert_allclose(np.diff(short_vlp16.stamps), sweep)
    assert frame.stamp == pytest.approx(short_vlp16.stamps[3])
    np.testing.assert_array_equal(frame.gt_pose, short_vlp16.gt_poses[3])
    # The pose is a function of time alone: asking for one stamp gives the same pose as for all of them.
    np.testing.assert_allclose(short_vlp16.plan.route.pose_at(short_vlp16.stamps[3:4])[0], frame.gt_pose, atol=1e-12)


def test_motion_distortion_is_the_sensor_motion_during_the_sweep(short_uri):
    raw_seq = open_sequence(short_uri + "&frames=40")
    desk_seq = open_sequence(short_uri + "&frames=40&deskewed=1")
    index = 30  # well under way
    raw, desk = raw_seq[index], desk_seq[index]
    assert desk.times is None  # nothing left to compensate, so nothing to compensate with
    sensor = raw_seq.sim_sensor
    start = raw_seq.stamps[index] - sensor.sweep_s
    column = np.rint(raw.times / (sensor.sweep_s / sensor.columns)).astype(int)
    column_poses = raw_seq.plan.route.pose_at(start + sensor.column_times())[column]
    # Each raw point is in the sensor frame of its firing time; the deskewed one in the sweep-end frame.
    world_raw = np.einsum("nij,nj->ni", column_poses[:, :3, :3], raw.points) + column_poses[:, :3, 3]
    world_desk = transform_points(desk.gt_pose, desk.points)
    np.testing.assert_allclose(world_raw, world_desk, atol=1e-6)
    speed = np.linalg.norm(raw_seq.gt_poses[index, :3, 3] - raw_seq.gt_poses[index - 1, :3, 3]) / sensor.sweep_s
    assert speed > 3.0
    shift = np.linalg.norm(raw.points - desk.points, axis=1)
    assert shift.max() > 0.5 * speed * sensor.sweep_s  # the first columns lag by almost a whole sweep


def test_town_revisits_where_the_ground_truth_says_so():
    seq = open_sequence("sim:town?seed=1&sensor=vlp16")
    assert 1000 < seq.path_length() < 2000
    speeds = np.linalg.norm(np.diff(seq.gt_poses[:, :3, 3], axis=0), axis=1) * seq.sensor.rate_hz
    assert 7.0 < speeds.mean() < 12.0
    pairs = revisit_pairs(seq.gt_poses, seq.stamps, radius_m=5.0, min_gap_s=30.0)
    assert len(pairs) > 50
    heading = np.einsum("ij,ij->i", seq.gt_poses[pairs[:, 0], :2, 0], seq.gt_poses[pairs[:, 1], :2, 0])
    assert (heading < -0.9).any(), "no revisit in the opposite direction"
    # The scans of a revisit see the same place: in world coordinates they overlap.
    from scipy.spatial import cKDTree

    def world_points(index):
        frame = seq[int(index)]
        return transform_points(frame.gt_pose, frame.points[np.linalg.norm(frame.points, axis=1) < 30])

    gaps = np.linalg.norm(seq.gt_poses[pairs[:, 0], :3, 3] - seq.gt_poses[pairs[:, 1], :3, 3], axis=1)
    i, j = pairs[np.argmin(gaps)]
    reference = cKDTree(world_points(i))
    revisit, _ = reference.query(world_points(j))
    elsewhere = int(np.argmax(np.linalg.norm(seq.gt_poses[:, :3, 3] - seq.gt_poses[i, :3, 3], axis=1)))
    control, _ = reference.query(world_points(elsewhere))
    assert np.median(revisit) < 0.5  # sparse VLP-16 rings, not quite from the same spot
    assert np.median(control) > 4 * np.median(revisit)


def test_campus_sessions_share_a_world_and_change_between_sessions():
    sessions = open_sessions("sim:campus?seed=2&sessions=2&length_m=80&sensor=vlp16&frames=5")
    assert len(sessions) == 2
    keys = [s.plan.world_key for s in sessions]
    assert keys[0][:4] == keys[1][:4]  # same town and blocks
    assert keys[0][4] != keys[1][4]  # season and parked cars differ
    for seq in sessions:
        error = np.linalg.norm(seq.positions - seq.gt_poses[:, :3, 3], axis=1)
        assert 0.05 < error.mean() < 10.0  # GPS-like fixes, not the ground truth
    from odometry.sim.sequence import scene_for

    worlds = [scene_for(s.plan).world for s in sessions]
    foliage = [int((w.materials == 5).sum()) for w in worlds]
    assert foliage[1] < 0.8 * foliage[0]  # autumn has fewer leaves than summer


def _kitti_line(pose):
    return " ".join(f"{v:.9f}" for v in pose[:3].ravel())


def _kitti_cam0_drive(path: Path) -> Path:
    """KITTI cam0 poses (z forward, y down): a 40 m straight drive along cam z with a gentle left turn."""
    lines = []
    for k in range(60):
        yaw = 0.004 * k  # left turn: rotation about -y_cam (y points down)
        c, s = np.cos(yaw), np.sin(yaw)
        pose = np.eye(4)
        pose[:3, :3] = [[c, 0, -s], [0, 1, 0], [s, 0, c]]
        pose[:3, 3] = [-0.3 * k * np.sin(yaw / 2), 0.0, 0.7 * k]
        lines.append(_kitti_line(pose))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_trajectory_from_kitti_cam0_poses_is_turned_z_up(tmp_path):
    path = _kitti_cam0_drive(tmp_path / "00.txt")
    seq = open_sequence(f"sim:trajectory?poses={path}&sensor=vlp16&frames=20&mount=none")
    gt = seq.gt_poses
    assert len(seq) == 20
    step = gt[-1, :3, 3] - gt[0, :3, 3]
    assert step[0] > 5 and abs(step[2]) < 1e-6  # forward is +x, height unchanged
    assert gt[-1, 1, 3] > 0  # turning left is +y
    np.testing.assert_allclose(gt[:, :3, 2], np.tile([0, 0, 1], (20, 1)), atol=1e-9)  # z stays up
    frame = seq[10]
    ground = frame.points[np.abs(frame.points[:, 0]) < 10]
    assert np.percentile(ground[:, 2], 5) == pytest.approx(-1.73, abs=0.2)  # the road is under the sensor


def test_the_lidar_sits_where_kittis_velodyne_does(tmp_path):
    from odometry.datasets.kitti import cam0_to_lidar_poses
    from odometry.sim.export import KITTI_TR, calib_text
    from odometry.sim.trajectory import load_poses

    path = _kitti_cam0_drive(tmp_path / "00.txt")
    cam = read_kitti_poses(path)
    # The default is KITTI's own rig: LiDAR poses inv(Tr) @ P @ Tr, as KITTI's development kit defines them.
    _, lidar = load_poses(str(path))
    np.testing.assert_allclose(lidar, np.linalg.inv(KITTI_TR) @ cam @ KITTI_TR, atol=1e-12)
    # A calibration file's Tr: here one whose velodyne looks 2 deg further down than the camera.
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("x", -2.0, degrees=True).as_matrix()  # about cam x (right): nose down
    calib = tmp_path / "calib.txt"
    calib.write_text(calib_text(tilt @ KITTI_TR))
    _, tilted = load_poses(str(path), mount=str(calib))
    np.testing.assert_allclose(tilted, cam0_to_lidar_poses(cam, tilt @ KITTI_TR), atol=1e-12)
    # The simulated road is level and the sensor looks down at it by the file's 2 deg, less the 0.41 deg by which
    # KITTI's velodyne looks up from the camera, so the road ahead of it rises in the scan.
    seq = open_sequence(f"sim:trajectory?poses={path}&sensor=hdl64&frames=12&mount={calib}&deskewed=1")
    points = seq[10].points
    road = points[(np.abs(points[:, 1]) < 2) & (np.abs(points[:, 0]) > 5) & (np.abs(points[:, 0]) < 20)]
    road = road[road[:, 2] < -1.0]
    slope = np.polyfit(road[:, 0], road[:, 2], 1)[0]
    assert np.degrees(np.arctan(slope)) == pytest.approx(2.0 - 0.41, abs=0.15)
    with pytest.raises(DataError, match="nope.txt"):
        open_sequence(f"sim:trajectory?poses={path}&mount={tmp_path / 'nope.txt'}")


def test_trajectory_from_tum(tmp_path):
    stamps = np.arange(40) * 0.1
    poses = np.repeat(np.eye(4)[None], 40, axis=0)
    poses[:, 0, 3] = 1.0 * np.arange(40)
    path = tmp_path / "traj.tum"
    write_tum_poses(path, stamps, poses)
    seq = open_sequence(f"sim:trajectory?poses={path}&sensor=vlp16")
    np.testing.assert_allclose(seq.gt_poses[:, 0, 3], 1.0 * np.arange(1, len(seq) + 1), atol=1e-9)


@pytest.mark.parametrize(
    ("uri", "error", "match"),
    [
        ("sim:village", ConfigError, "unknown simulator scenario"),
        ("sim:town?sensor=hdl128", ConfigError, "unknown sensor"),
        ("sim:town?seed=one", ConfigError, "seed='one' must be an integer"),
        ("sim:town?seed=1.5", ConfigError, "must be an integer"),
        ("sim:town?lenght_m=50", ConfigError, "does not take option"),
        ("sim:town?frames=0", ConfigError, "frames must be"),
        ("sim:campus?sessions=2&session=2", ConfigError, "session must lie"),
        ("sim:trajectory", ConfigError, "needs poses=FILE"),
        ("sim:trajectory?poses=/nonexistent/poses.txt", DataError, "does not exist"),
    ],
)
def test_bad_uris_get_clear_errors(uri, error, match):
    with pytest.raises(error, match=match):
        open_sequence(uri)


def test_unreadable_trajectory_file(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("1 2 3 oops\n")
    with pytest.raises(DataError, match="bad.txt"):
        open_sequence(f"sim:trajectory?poses={path}")
