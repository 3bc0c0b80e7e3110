"""The road surface under a recorded trajectory: the sensor stands on it at the mounting height, with the
slope its own pitch implies, wherever the file's heights say otherwise; and a frame's ground truth does not
depend on which frames are rendered."""

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from odometry.base.errors import ConfigError
from odometry.base.pose_files import write_tum_poses
from odometry.datasets import open_sequence
from odometry.sim.ground import GridTerrain, fit_road
from odometry.sim.materials import Material
from odometry.sim.sensors import MOUNT_HEIGHT_M
from odometry.sim.trajectory import load_poses


def _drive(count: int, speed: float, heights: np.ndarray, pitch_deg: np.ndarray, yaw_rate: float = 0.0):
    """z-up poses at 10 Hz: forward at ``speed``, turning at ``yaw_rate`` rad/s, with the given heights and
    pitch (positive nose up)."""
    stamps = np.arange(count) * 0.1
    yaw = yaw_rate * stamps
    step = speed * 0.1
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * step, axis=0) - [step, 0.0]
    poses = np.repeat(np.eye(4)[None], count, axis=0)
    # Rotation.from_euler("ZYX", (yaw, pitch, roll)): a positive Y angle points the nose down, hence the minus.
    poses[:, :3, :3] = Rotation.from_euler("ZYX", np.column_stack([yaw, -np.radians(pitch_deg), 0 * yaw])).as_matrix()
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = heights
    return stamps, poses


def _slope_under(terrain: GridTerrain, poses: np.ndarray) -> np.ndarray:
    """Road slope (deg) along each pose's heading."""
    forward = poses[:, :2, 0] / np.linalg.norm(poses[:, :2, 0], axis=1, keepdims=True)
    gradient = terrain.gradient(poses[:, 0, 3], poses[:, 1, 3])
    return np.degrees(np.arctan(np.einsum("ij,ij->i", gradient, forward)))


def test_grid_terrain_gradient_is_the_derivative_of_its_height():
    rng = np.random.default_rng(0)
    terrain = GridTerrain((-10.0, -20.0), 4.0, rng.normal(0.0, 1.0, (12, 9)))
    x, y = rng.uniform(-9.0, 30.0, 200), rng.uniform(-19.0, 10.0, 200)
    step = 1e-5
    numeric = np.column_stack(
        [
            (terrain.height(x + step, y) - terrain.height(x - step, y)) / (2 * step),
            (terrain.height(x, y + step) - terrain.height(x, y - step)) / (2 * step),
        ]
    )
    np.testing.assert_allclose(terrain.gradient(x, y), numeric, atol=1e-6)


def test_heights_that_contradict_the_pitch_give_way_to_it():
    # KITTI 08 in miniature: the file climbs 14 m over its first 26 m while the sensor stays level.
    count = 1200
    heights = MOUNT_HEIGHT_M + 14.0 * np.clip((np.arange(count) * 0.5 - 10.0) / 26.0, 0.0, 1.0)
    stamps, poses = _drive(count, 5.0, heights, np.zeros(count))
    fit = fit_road(stamps, poses, 40.0)
    slope = _slope_under(fit.terrain, fit.poses)
    assert np.abs(slope).max() < 0.5  # a level sensor drives on a level road
    assert np.abs(np.diff(fit.poses[:, 2, 3])).max() < 0.01  # no 0.27 m steps between frames
    np.testing.assert_array_equal(fit.poses[:, :2, 3], poses[:, :2, 3])  # the path and
    np.testing.assert_array_equal(fit.poses[:, :3, :3], poses[:, :3, :3])  # the orientations are kept
    ground = fit.terrain.height(fit.poses[:, 0, 3], fit.poses[:, 1, 3])
    np.testing.assert_allclose(fit.poses[:, 2, 3] - ground, MOUNT_HEIGHT_M, atol=1e-9)


def test_a_consistent_climb_and_the_mount_pitch_are_kept():
    # A 4 % climb seen by a sensor that looks 1 deg down: heights and pitch agree once the mount is known.
    count, speed = 300, 8.0
    s = np.arange(count) * speed * 0.1
    climb = np.degrees(np.arctan(0.04))
    stamps, poses = _drive(count, speed, MOUNT_HEIGHT_M + 0.04 * (s - s[0]), np.full(count, climb - 1.0), 0.05)
    fit = fit_road(stamps, poses, 40.0)
    assert fit.mount_pitch_deg == pytest.approx(1.0, abs=0.05)
    assert np.abs(fit.height_change_m).max() < 0.05
    np.testing.assert_allclose(_slope_under(fit.terrain, fit.poses), climb, atol=0.1)


def test_two_passes_with_different_gps_heights_drive_on_one_road():
    # Out and back along the same street; the file's heights disagree by 3 m between the passes.
    count = 240
    stamps = np.arange(2 * count) * 0.1
    poses = np.repeat(np.eye(4)[None], 2 * count, axis=0)
    poses[:count, 0, 3] = np.arange(count) * 0.8
    poses[count:, 0, 3] = poses[count - 1, 0, 3] - np.arange(count) * 0.8
    poses[count:, 1, 3] = 3.5  # the other lane
    poses[count:, :3, :3] = Rotation.from_euler("Z", np.pi).as_matrix()
    poses[:, 2, 3] = MOUNT_HEIGHT_M + np.where(np.arange(2 * count) < count, 0.0, 3.0)
    fit = fit_road(stamps, poses, 40.0)
    there, back = fit.poses[40 : count - 40, 2, 3], fit.poses[count + 40 : -40, 2, 3][::-1]
    np.testing.assert_allclose(there, back, atol=0.15)


def test_ground_truth_does_not_depend_on_the_window(tmp_path):
    stamps, poses = _drive(300, 9.0, MOUNT_HEIGHT_M + np.linspace(0.0, 8.0, 300), np.zeros(300), 0.03)
    path = tmp_path / "drive.tum"
    write_tum_poses(path, stamps, poses)
    uri = f"sim:trajectory?poses={path}&sensor=vlp16"
    whole = open_sequence(uri).gt_poses
    np.testing.assert_allclose(open_sequence(uri + "&frames=30").gt_poses, whole[:30], atol=1e-9)
    np.testing.assert_allclose(open_sequence(uri + "&start=100&frames=30").gt_poses, whole[100:130], atol=1e-9)


def test_the_sensor_sees_the_road_its_pose_stands_on(tmp_path):
    # Heights that climb steeply under a level sensor: the rendered road is under the sensor, level.
    count = 200
    heights = MOUNT_HEIGHT_M + np.clip(np.arange(count) * 0.6 - 12.0, 0.0, 10.0)
    stamps, poses = _drive(count, 6.0, heights, np.zeros(count))
    path = tmp_path / "steep.tum"
    write_tum_poses(path, stamps, poses)
    seq = open_sequence(f"sim:trajectory?poses={path}&sensor=hdl64&frames=60&deskewed=1&calib=0&noise=0.005")
    for index in (0, 25, 55):
        sweep = seq.render(index)
        road = np.isin(sweep.materials, [Material.ASPHALT, Material.PAINT])
        near = sweep.points[road & (np.linalg.norm(sweep.points[:, :2], axis=1) < 10.0)]
        # The plane through the near ground: its height under the sensor and its tilt.
        design = np.column_stack([near[:, 0], near[:, 1], np.ones(len(near))])
        (gx, gy, height), *_ = np.linalg.lstsq(design, near[:, 2], rcond=None)
        assert height == pytest.approx(-MOUNT_HEIGHT_M, abs=0.05)
        assert np.degrees(np.arctan(np.hypot(gx, gy))) < 0.5


def test_a_start_beyond_the_file_is_refused(tmp_path):
    stamps, poses = _drive(50, 5.0, np.full(50, MOUNT_HEIGHT_M), np.zeros(50))
    path = tmp_path / "short.tum"
    write_tum_poses(path, stamps, poses)
    with pytest.raises(ConfigError, match="start=60: the trajectory has 50 poses"):
        open_sequence(f"sim:trajectory?poses={path}&start=60")


def _slope_minus_pitch_deg(poses: np.ndarray, baseline_m: float = 10.0) -> np.ndarray:
    """Per pose: the path's slope over the next ``baseline_m`` of horizontal travel, less the elevation of the
    forward axis over it (a constant, the mount's pitch, where heights and orientations agree)."""
    xy, z = poses[:, :2, 3], poses[:, 2, 3]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    first = np.arange(len(poses))
    last = np.searchsorted(travelled, travelled + baseline_m)
    first, last = first[last < len(poses)], last[last < len(poses)]
    slope = np.arctan2(z[last] - z[first], travelled[last] - travelled[first])
    forward = 0.5 * (poses[first, :3, 0] + poses[last, :3, 0])
    elevation = np.arctan2(forward[:, 2], np.linalg.norm(forward[:, :2], axis=1))
    return np.degrees(slope - elevation)


@pytest.mark.skipif(not os.environ.get("LOOPCLOSURE_TEST_DATA"), reason="needs LOOPCLOSURE_TEST_DATA (KITTI poses)")
def test_kitti_08_ground_truth_agrees_with_its_own_orientations():
    # The official 08 climbs 14 m over its first 80 frames (26 m of road) under a camera pitched < 1 deg.
    path = Path(os.environ["LOOPCLOSURE_TEST_DATA"]) / "kitti_gt_poses" / "08.txt"
    _, file_poses = load_poses(str(path))
    gt = open_sequence(f"sim:trajectory?poses={path}&frames=400").gt_poses
    # gt_poses[k] is the pose at the end of sweep k: the file's pose k + 1.
    np.testing.assert_allclose(gt[:, :2, 3], file_poses[1:401, :2, 3], atol=1e-6)
    in_file = _slope_minus_pitch_deg(file_poses[1:401])
    simulated = _slope_minus_pitch_deg(gt)
    assert np.abs(in_file - np.median(in_file)).max() > 20.0  # the file's heights contradict its pitch,
    assert np.abs(simulated - np.median(simulated)).max() < 1.5  # the simulated ones follow it
    assert file_poses[80, 2, 3] - file_poses[1, 2, 3] > 13.0
    assert abs(gt[79, 2, 3] - gt[0, 2, 3]) < 1.0
