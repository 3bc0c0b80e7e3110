"""The README's plug-in example, run as written on poses from another source: ground truth plus noise."""

import numpy as np
from _loop_world import ate, drive

from odometry.base.geometry import invert, yaw_pose


def noisy_odometry(gt: np.ndarray, seed: int = 7) -> np.ndarray:
    """Ground-truth steps composed with random yaw and translation errors (a random walk, no bias)."""
    rng = np.random.default_rng(seed)
    poses = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:], strict=True):
        noise = yaw_pose(rng.normal(0.0, 0.01), rng.normal(0.0, 0.05, 3) * [1, 1, 0.2])
        poses.append(poses[-1] @ invert(a) @ b @ noise)
    return np.array(poses)


def test_readme_plugin_example():
    gt, _, scans = drive()
    odometry = noisy_odometry(gt)
    my_keyframes = [(points, None, pose) for points, pose in zip(scans, odometry, strict=True)]
    t = np.arange(len(my_keyframes), dtype=float)
    found = []

    # --- README example (keep in sync) ---
    from loopclosure.closer import LoopCloser

    closer = LoopCloser(descriptor="scancontext")
    for i, (points, intensity, pose) in enumerate(my_keyframes):  # pose: your odometry T_world_sensor
        for loop in closer.add_keyframe(i, points, intensity, pose, stamp=t[i]):
            print(f"loop {loop.query_id} -> {loop.match_id}, inliers {loop.inlier_ratio:.0%}")
            found.append(loop)
    corrected = closer.optimized_poses()  # {keyframe id: optimised 4x4 T_world_sensor}
    # --- end of example ---

    assert len(found) >= 3
    for loop in found:  # every loop is a true revisit: its relative pose matches the ground truth
        true = invert(gt[loop.match_id]) @ gt[loop.query_id]
        assert np.linalg.norm(true[:3, 3] - loop.relative_pose[:3, 3]) < 0.2
    est = np.array([corrected[i] for i in range(len(gt))])
    assert ate(gt, est) < 0.5 * ate(gt, odometry)
