"""Gravity from vertical structure (loopclosure.gravity) and the attitude factors it becomes in the pose graph."""

import numpy as np
import pytest
from _loop_world import box_surface, drive, scan, world
from scipy.spatial.transform import Rotation

from loopclosure.closer import LoopCloser, LoopCloserConfig
from loopclosure.gravity import GravityConfig, estimate_up
from loopclosure.posegraph import PoseGraph, PoseGraphConfig
from odometry.base.errors import DataError
from odometry.base.geometry import invert, make_pose, yaw_pose

UP = np.array([0.0, 0.0, 1.0])


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _tilted(roll_deg, pitch_deg, yaw=0.3, position=(16.0, 0.0, 0.0)) -> np.ndarray:
    rotation = Rotation.from_euler("zyx", [yaw, np.radians(pitch_deg), np.radians(roll_deg)]).as_matrix()
    return make_pose(rotation, np.asarray(position))


@pytest.mark.parametrize("roll, pitch", [(0.0, 0.0), (2.0, -3.0), (-6.0, 4.0)])
def test_up_of_a_tilted_scan_among_buildings(roll, pitch):
    points = world(seed=3)
    pose = _tilted(roll, pitch)
    local = scan(points, pose, np.random.default_rng(1))
    truth = pose[:3, :3].T @ UP
    predicted = Rotation.from_rotvec([0.1, -0.08, 0.0]).apply(truth)  # the estimate's tilt 7 deg off
    found = estimate_up(local, predicted)
    assert found is not None and found.normals >= 100
    assert _angle_deg(found.up, truth) < 0.25
    # The covariance lies in the plane perpendicular to up, and claims no less than the model-error floor.
    assert np.linalg.norm(found.covariance @ found.up) < 1e-9
    variances = np.linalg.eigvalsh(found.covariance)[1:]
    assert np.all(variances >= np.radians(GravityConfig().sigma_floor_deg) ** 2 * 0.999)


def test_the_claimed_tilt_sigma_is_the_spread_over_noise_draws():
    # Without the model-error floor the covariance is the estimate's own statistics: over 30 scans of the same
    # place that differ only in their range noise, the up spreads as much as it claims (independent of its maths).
    points = world(seed=3)
    pose = _tilted(-1.2, 1.7)
    truth = pose[:3, :3].T @ UP
    config = GravityConfig(sigma_floor_deg=1e-3)
    found = [estimate_up(scan(points, pose, np.random.default_rng(100 + k)), truth, config) for k in range(30)]
    ups = np.array([f.up for f in found])
    spread = np.cov((ups - ups.mean(axis=0)).T)
    claimed = np.mean([f.covariance for f in found], axis=0)
    for direction in np.linalg.eigh(claimed)[1][:, 1:].T:  # the two tilt directions
        ratio = np.sqrt(direction @ spread @ direction / (direction @ claimed @ direction))
        assert 0.5 < ratio < 2.0


def test_parallel_walls_fix_roll_but_not_pitch():
    # A street canyon along x: two long walls, normals +-y only; the ground alone says nothing of gravity.
    walls = np.concatenate([box_surface((0.0, 9.0), (200.0, 2.0, 10.0)), box_surface((0.0, -9.0), (200.0, 2.0, 10.0))])
    gx, gy = np.meshgrid(np.arange(-40, 40, 0.5), np.arange(-7, 7, 0.5))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    points = np.concatenate([walls, ground]) - [0.0, 0.0, 1.8]
    rng = np.random.default_rng(2)
    local = points[np.linalg.norm(points[:, :2], axis=1) < 30]
    found = estimate_up(local + rng.normal(0, 0.02, local.shape), UP + [0.05, 0.05, 0.0])
    assert found is not None
    config = GravityConfig()
    along_x = np.array([1.0, 0.0, 0.0]) @ found.covariance @ np.array([1.0, 0.0, 0.0])
    along_y = np.array([0.0, 1.0, 0.0]) @ found.covariance @ np.array([0.0, 1.0, 0.0])
    assert along_x == pytest.approx(np.radians(config.max_sigma_deg) ** 2, rel=0.01)  # pitch: no information
    assert along_y < 4 * np.radians(config.sigma_floor_deg) ** 2  # roll: fixed by the walls
    assert abs(np.degrees(np.arcsin(found.up[1]))) < 0.3  # ... and right


def test_open_ground_and_empty_scans_give_no_estimate():
    gx, gy = np.meshgrid(np.arange(-30, 30, 0.3), np.arange(-30, 30, 0.3))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)])
    assert estimate_up(ground, UP) is None
    assert estimate_up(np.zeros((0, 3)), UP) is None


def test_gravity_factors_remove_the_tilt_drift_of_odometry():
    # 60 keyframes 3 m apart on level ground; the odometry pitches down 0.15 deg per step and rolls a little.
    steps = [yaw_pose(0.02, [3.0, 0.0, 0.0]) for _ in range(60)]
    gt = [np.eye(4)]
    for step in steps:
        gt.append(gt[-1] @ step)
    drift = make_pose(Rotation.from_euler("xy", np.radians([0.05, 0.15])).as_matrix())
    odo = [np.eye(4)]
    for a, b in zip(gt[:-1], gt[1:], strict=True):
        odo.append(odo[-1] @ invert(a) @ b @ drift)
    plain, held = PoseGraph(), PoseGraph()
    rng = np.random.default_rng(0)
    for k, pose in enumerate(odo):
        plain.add_keyframe(k, pose, float(k))
        held.add_keyframe(k, pose, float(k))
        measured = Rotation.from_rotvec(rng.normal(0, np.radians(0.2), 3)).apply(gt[k][:3, :3].T @ UP)
        held.add_gravity(k, measured, np.radians(0.3) ** 2 * (np.eye(3) - np.outer(measured, measured)), UP)
    held.optimize(5)
    plain.optimize(5)
    tilt = {
        name: [
            _angle_deg(p[:3, :3] @ gt_pose[:3, :3].T @ UP, UP)
            for p, gt_pose in zip([g.poses()[k] for k in range(len(gt))], gt, strict=True)
        ]
        for name, g in (("plain", plain), ("held", held))
    }
    assert max(tilt["plain"]) > 8.0  # 60 x 0.16 deg
    assert max(tilt["held"]) < 0.5
    heights = np.array([held.poses()[k][2, 3] for k in range(len(gt))])
    assert np.abs(heights).max() < 1.0 < np.abs([plain.poses()[k][2, 3] for k in range(len(gt))]).max()
    # Yaw is not gravity's to fix: the heading the odometry gave stays.
    yaw = [np.arctan2(held.poses()[k][1, 0], held.poses()[k][0, 0]) for k in (30, 60)]
    np.testing.assert_allclose(yaw, [np.arctan2(o[1, 0], o[0, 0]) for o in (odo[30], odo[60])], atol=np.radians(0.5))
    assert sum(f.kind == "gravity" for f in held.active_factors) == len(gt)


def test_bad_gravity_input():
    graph = PoseGraph()
    graph.add_keyframe(0, np.eye(4), 0.0)
    with pytest.raises(DataError, match="direction"):
        graph.add_gravity(0, np.zeros(3), np.eye(3), UP)
    with pytest.raises(DataError, match="direction"):
        graph.add_gravity(0, [np.nan, 0, 1], np.eye(3), UP)


def _up_a_slope(n=80, step=4.0, slope_deg=8.0, turn=0.01) -> list[np.ndarray]:
    """Ground truth up a constant slope round a long bend: the sensor is pitched with the road."""
    poses, position = [], np.zeros(3)
    for k in range(n):
        rotation = Rotation.from_euler("zy", [turn * k, -np.radians(slope_deg)]).as_matrix()
        poses.append(make_pose(rotation, position.copy()))
        position = position + rotation @ [step, 0.0, 0.0]
    return poses


def test_gravity_on_a_slope_leaves_the_heading():
    # Exact odometry, noisy measured up (0.3 deg). The odometry's tight tilt sigma must be about the world's
    # horizontal axes: about the pitched sensor's own axes, the graph buys gravity's tilt with heading instead.
    gt = _up_a_slope()
    config = PoseGraphConfig(odometry_tilt_sigma_per_m=2e-4, prior_sigmas=[1.0, 1.0, 1e-6, 1e-4, 1e-4, 1e-4])
    world, body = PoseGraph(config), PoseGraph(config)
    rng = np.random.default_rng(0)
    for k, pose in enumerate(gt):
        world.add_keyframe(k, pose, float(k))
        body.add_pose(k, pose, pose, float(k))
        if k == 0:
            body.add_prior(0, pose)
        else:  # the same sigmas, about the sensor's axes
            body.add_odometry(k - 1, k, invert(gt[k - 1]) @ pose, body.odometry_information(4.0))
        measured = Rotation.from_rotvec(rng.normal(0, np.radians(0.3), 3)).apply(pose[:3, :3].T @ UP)
        covariance = np.radians(0.3) ** 2 * (np.eye(3) - np.outer(measured, measured))
        world.add_gravity(k, measured, covariance, UP)
        body.add_gravity(k, measured, covariance, UP)
    world.optimize(5)
    body.optimize(5)

    def worst(graph):
        poses = graph.poses()
        heading = [abs(_yaw(poses[k]) - _yaw(gt[k])) for k in range(len(gt))]
        position = [np.linalg.norm(poses[k][:3, 3] - gt[k][:3, 3]) for k in range(len(gt))]
        return np.degrees(max(heading)), max(position)

    heading_deg, position_m = worst(world)
    assert heading_deg < 0.1 and position_m < 0.3
    assert worst(body)[0] > 5 * heading_deg  # the failure the world-frame noise avoids


def _yaw(pose: np.ndarray) -> float:
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def test_the_drift_gate_opens_for_a_tilting_odometry_only():
    # The same scans twice: once with an odometry whose tilt is right (it drifts in yaw only), once pitching
    # 0.06 deg more at every 4 m step (KISS-ICP's VLP-16 tilt drift, 0.013 deg/m). Only the second gets gravity
    # factors, for every keyframe, and loses its tilt.
    gt, level_odometry, scans = drive()
    pitch = make_pose(Rotation.from_euler("y", np.radians(0.06)).as_matrix())
    tilting = [level_odometry[0]]
    for a, b in zip(level_odometry[:-1], level_odometry[1:], strict=True):
        tilting.append(tilting[-1] @ invert(a) @ b @ pitch)
    config = LoopCloserConfig(gravity={"gate_keyframes": 5, "drift_gate_deg": 0.5})
    level, tilted = LoopCloser("scancontext", config), LoopCloser("scancontext", config)
    from_start = LoopCloser("scancontext", LoopCloserConfig(gravity={"drift_gate_deg": 0}))
    for i, points in enumerate(scans):
        level.add_keyframe(i, points, None, level_odometry[i], stamp=float(i))
        tilted.add_keyframe(i, points, None, tilting[i], stamp=float(i))
        from_start.add_keyframe(i, points, None, tilting[i], stamp=float(i))
    assert not level.gravity_active and not any(f.kind == "gravity" for f in level.graph.active_factors)
    assert tilted.gravity_active
    measured = sum(k.up is not None for k in tilted.keyframes.values())
    assert measured > 0.9 * len(scans)
    assert sum(f.kind == "gravity" for f in tilted.graph.active_factors) == measured
    poses = tilted.optimized_poses()
    tilt = [_angle_deg(poses[i][:3, :3] @ gt[i][:3, :3].T @ UP, UP) for i in range(len(scans))]
    drifted = [_angle_deg(tilting[i][:3, :3] @ gt[i][:3, :3].T @ UP, UP) for i in range(len(scans))]
    assert max(drifted) > 0.5 and max(tilt) < 0.5 * max(drifted)
    # The graph is rebuilt when the gate opens: as if the factors had held it from the first keyframe.
    start = from_start.optimized_poses()
    for i in range(len(scans)):
        assert np.linalg.norm(poses[i][:3, 3] - start[i][:3, 3]) < 0.01
        assert _angle_deg(poses[i][:3, 0], start[i][:3, 0]) < 0.01
