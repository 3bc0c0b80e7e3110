"""KISS-ICP front end: intensity stays aligned with deskewed points, keyframe thresholds, skipped frames."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.linalg import expm, logm

from odometry.base.geometry import make_pose, relative, rotation_angle, transform_points, yaw_pose
from odometry.base.sensors import get_sensor
from odometry.frame import make_frame
from odometry.frontend import Frontend, FrontendConfig, KeyframeSelector, SkippedFrameWarning

SWEEP_S = 0.1


def _world(rng: np.random.Generator) -> np.ndarray:
    """A street: ground, two facades with bays, and boxes, as a dense static point set."""
    ground = np.column_stack([rng.uniform(-40, 80, 30000), rng.uniform(-12, 12, 30000), np.full(30000, -1.7)])
    walls = []
    for side in (-1, 1):
        x = rng.uniform(-40, 80, 15000)
        depth = 10.0 + 1.5 * (np.floor(x / 7.0) % 2)  # bays every 7 m give the ICP something along x
        walls.append(np.column_stack([x, side * depth, rng.uniform(-1.7, 6.0, 15000)]))
    centres = rng.uniform([-40, -8, -1.7], [80, 8, -1.7], (30, 3))
    boxes = (centres[:, None, :] + rng.uniform([-0.5, -0.5, 0], [0.5, 0.5, 2.0], (30, 300, 3))).reshape(-1, 3)
    return np.concatenate([ground, *walls, boxes])


def _twist_pose(delta: np.ndarray, fraction: float) -> np.ndarray:
    """exp(fraction * log(delta)): the constant-velocity motion over a fraction of one sweep."""
    return expm(fraction * logm(delta).real)


def _sweep(world, pose_end, delta, rng, index, n=6000, far=None):
    """Points of ``world`` seen during a sweep that ends at ``pose_end`` while moving by ``delta`` per sweep."""
    near = world[np.linalg.norm(world - pose_end[:3, 3], axis=1) < 60.0]
    chosen = near[rng.choice(len(near), size=min(n, len(near)), replace=False)]
    s = rng.uniform(0.0, 1.0, len(chosen))
    # Quantised times keep the per-point exact reference (one expm per distinct time) cheap.
    s = np.round(s * 20) / 20
    s[0], s[-1] = 0.0, 1.0
    points = np.empty_like(chosen)
    for value in np.unique(s):
        sel = s == value
        pose_t = pose_end @ _twist_pose(delta, value - 1.0)
        points[sel] = transform_points(np.linalg.inv(pose_t), chosen[sel])
    if far is not None:
        points = points / np.linalg.norm(points, axis=1, keepdims=True) * far
    return make_frame(
        points,
        intensity=np.arange(len(points), dtype=np.float32),  # intensity = raw index: alignment is checkable
        times=s * SWEEP_S,
        stamp=index * SWEEP_S,
        index=index,
    )


@pytest.fixture(scope="module")
def drive():
    """Ten sweeps of a car doing 1 m and 1 deg per sweep along the street."""
    rng = np.random.default_rng(3)
    world = _world(rng)
    delta = yaw_pose(math.radians(1.0), np.array([1.0, 0.0, 0.0]))
    poses = [np.eye(4)]
    for _ in range(9):
        poses.append(poses[-1] @ delta)
    frames = [_sweep(world, poses[i], delta, rng, i) for i in range(10)]
    return world, delta, poses, frames


def _config(**kw) -> FrontendConfig:
    return FrontendConfig(max_range=60.0, min_range=1.0, voxel_size=0.5, **kw)


def test_deskew_matches_kiss_icp_and_keeps_intensity_aligned(drive):
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    _, _, _, frames = drive
    frontend = Frontend(get_sensor("hdl64"), _config())
    for frame in frames[:4]:
        frontend.register(frame)
    delta = frontend.odometry.last_delta.copy()
    assert np.linalg.norm(delta[:3, 3]) > 0.5  # a real motion estimate, or the test checks nothing

    frame = frames[4]
    points, intensity = frontend.deskew(frame)

    # KISS-ICP's own deskew + crop of the same raw scan with the same motion estimate.
    cfg = load_config(None)
    cfg.data.max_range, cfg.data.min_range, cfg.mapping.voxel_size = 60.0, 1.0, 0.5
    reference = KissICP(cfg)
    reference.last_delta = delta
    kiss_points, _ = reference.register_frame(frame.points, frame.times)
    assert kiss_points.shape == points.shape
    np.testing.assert_allclose(points, kiss_points, atol=1e-9)

    # Intensity holds the raw index: each kept point must be that raw point deskewed by the closed form
    # exp((s - 1) log(delta)), s the time normalised over the sweep (KISS-ICP >= 1.2 deskews to the end).
    raw_index = intensity.astype(int)
    s = (frame.times - frame.times.min()) / (frame.times.max() - frame.times.min())
    expected = np.empty_like(points)
    for value in np.unique(s[raw_index]):
        sel = s[raw_index] == value
        expected[sel] = transform_points(_twist_pose(delta, value - 1.0), frame.points[raw_index][sel])
    np.testing.assert_allclose(points, expected, atol=1e-9)
    assert np.all(np.diff(raw_index) > 0)  # order kept, so nothing was shuffled


def _steps(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sweep translation (m) and rotation (deg) between consecutive poses."""
    rel = relative(poses[:-1], poses[1:])
    return np.linalg.norm(rel[:, :3, 3], axis=1), np.degrees(rotation_angle(rel))


def test_odometry_follows_the_motion_and_deskew_sharpens_the_scan(drive):
    world, _, poses, frames = drive
    frontend = Frontend(get_sensor("hdl64"), _config())
    estimated = np.stack([frontend.register(frame).pose for frame in frames])
    # Past KISS-ICP's zero-velocity start-up (the first sweeps are undeskewed), each step is the true 1 m, 1 deg.
    metres, degrees = _steps(estimated[5:])
    assert np.all(np.abs(metres - 1.0) < 0.1), metres
    assert np.all(np.abs(degrees - 1.0) < 0.3), degrees
    # The last scan, deskewed with the estimated motion and placed at the true end pose, lands on the world
    # points far better than the raw (distorted) scan does.
    from scipy.spatial import cKDTree

    tree = cKDTree(world)
    points, _ = frontend.deskew(frames[-1])
    deskewed, _ = tree.query(transform_points(poses[-1], points[:1000]))
    raw, _ = tree.query(transform_points(poses[-1], frames[-1].points[:1000]))
    assert np.median(deskewed) < 0.1 and np.median(deskewed) < 0.3 * np.median(raw)


def test_keyframe_selector_distance_threshold():
    selector = KeyframeSelector(distance_m=3.0, rotation_deg=20.0)
    poses = [make_pose(translation=np.array([0.4 * i, 0.0, 0.0])) for i in range(40)]
    flags = [selector.update(p) for p in poses]
    keys = np.flatnonzero(flags)
    assert keys[0] == 0
    gaps = np.diff(keys) * 0.4
    # Each keyframe is the first frame at or beyond 3 m of path since the previous one.
    assert np.all(gaps >= 3.0 - 1e-9) and np.all(gaps < 3.0 + 0.4)


def test_keyframe_selector_rotation_threshold():
    selector = KeyframeSelector(distance_m=100.0, rotation_deg=20.0)
    poses = [yaw_pose(math.radians(3.0 * i)) for i in range(30)]
    keys = np.flatnonzero([selector.update(p) for p in poses])
    turned = [
        math.degrees(float(rotation_angle(relative(poses[a], poses[b]))))
        for a, b in zip(keys[:-1], keys[1:], strict=True)
    ]
    assert keys[0] == 0 and len(keys) > 3
    assert all(20.0 - 1e-9 <= t < 23.0 for t in turned), turned


def test_frontend_marks_keyframes_with_their_deskewed_scan(drive):
    _, _, _, frames = drive
    frontend = Frontend(get_sensor("hdl64"), _config(keyframe_distance_m=2.0))
    steps = [frontend.register(frame) for frame in frames[:6]]
    keyframes = [s.keyframe for s in steps if s.keyframe is not None]
    assert [k.frame_index for k in keyframes][:3] == [0, 2, 4]  # 1 m per sweep, 2 m threshold
    for step in steps:
        key = step.keyframe
        if key is None:
            continue
        # The keyframe carries the scan the front end registered: range-filtered, intensity aligned, its pose.
        ranges = np.linalg.norm(key.points, axis=1)
        assert len(key.points) == len(key.intensity) > 0
        assert np.all((ranges > frontend.min_range) & (ranges < frontend.max_range))
        np.testing.assert_array_equal(key.pose, step.pose)
        assert key.stamp == frames[key.frame_index].stamp


def test_empty_or_far_scan_is_skipped_and_the_run_goes_on(drive):
    world, delta, poses, frames = drive
    far = _sweep(world, poses[6], delta, np.random.default_rng(9), 6, far=500.0)
    frontend = Frontend(get_sensor("hdl64"), _config())
    before = [frontend.register(frame) for frame in frames[:6]]
    predicted = before[-1].pose @ frontend.odometry.last_delta
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        step = frontend.register(far)
    assert step.skipped and "0 points in range" in step.reason
    assert any(issubclass(w.category, SkippedFrameWarning) for w in caught)
    # The skipped frame gets the constant-velocity prediction, and tracking resumes on the next frames.
    np.testing.assert_allclose(step.pose, predicted, atol=1e-12)
    after = [frontend.register(frame) for frame in frames[7:]]
    assert not any(s.skipped for s in after)
    metres, _ = _steps(np.stack([step.pose] + [s.pose for s in after]))
    assert np.all(np.abs(metres - 1.0) < 0.2), metres  # the prediction carries the estimate's own error
    assert frontend.skipped == [(6, step.reason)]
    assert len(frontend.poses) == 10


def test_reader_failure_is_recorded_as_skip():
    frontend = Frontend(get_sensor("hdl64"), _config())
    with pytest.warns(SkippedFrameWarning, match="frame 0"):
        step = frontend.skip(0, 0.0, "empty scan")
    assert step.skipped and np.allclose(step.pose, np.eye(4))
