import numpy as np
import pytest

from eval.metrics.loop_bound import perfect_loop_poses, true_revisits
from odometry.base.errors import PoseMismatchError
from odometry.base.geometry import cumulative_distance, invert, yaw_pose
from odometry.base.trajectory_metrics import ate


def square_laps(laps: int, side: float = 40.0, step: float = 1.0) -> np.ndarray:
    """Ground-truth poses driving a square ``laps`` times, one pose per ``step`` metres."""
    poses, heading, position = [], 0.0, np.zeros(3)
    per_side = int(side / step)
    for _ in range(laps * 4):
        for _ in range(per_side):
            poses.append(yaw_pose(heading, position.copy()))
            position = position + step * np.array([np.cos(heading), np.sin(heading), 0.0])
        heading += np.pi / 2
    return np.stack(poses)


def drifting_odometry(gt: np.ndarray, yaw_bias: float, rng: np.random.Generator) -> np.ndarray:
    """Chain the true steps with a constant yaw bias and some noise: drift that grows with the path."""
    odometry = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:], strict=True):
        step = invert(a) @ b
        noise = yaw_pose(yaw_bias + rng.normal(0.0, 1e-3), rng.normal(0.0, 0.01, 3))
        odometry.append(odometry[-1] @ step @ noise)
    return np.stack(odometry)


def test_true_revisits_match_brute_force():
    rng = np.random.default_rng(0)
    positions = np.cumsum(rng.normal(0.0, 2.0, (300, 3)) * [1, 1, 0.1], axis=0)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    expected = []
    for q in range(len(positions)):
        best, best_d = None, np.inf
        for m in range(q):
            d = np.linalg.norm(positions[m] - positions[q])
            if travelled[q] - travelled[m] > 30.0 and d < best_d:
                best, best_d = m, d
        if best is not None and best_d <= 5.0:
            expected.append((best, q))
    assert expected  # the random walk crosses itself
    assert true_revisits(positions, travelled, 5.0, 30.0) == expected


def test_perfect_loops_remove_most_of_the_drift_on_a_second_lap():
    gt = square_laps(2)
    odometry = drifting_odometry(gt, yaw_bias=2e-3, rng=np.random.default_rng(1))
    stamps = np.arange(len(gt)) * 0.1
    keyframes = list(range(0, len(gt), 3))
    bound = perfect_loop_poses(gt, odometry, stamps, keyframes)
    travelled = cumulative_distance(gt)[keyframes]
    assert len(bound.loops) > 40 and not bound.rejected
    # every loop joins a place to itself one 160 m lap earlier (the first lap's end closes on its start)
    assert all(abs(travelled[query] - travelled[match] - 160.0) <= 5.0 for match, query in bound.loops)
    before, after = ate(gt, odometry)["rmse"], ate(gt, bound.poses)["rmse"]
    assert before > 1.0
    assert after < 0.2 * before


def test_without_a_revisit_the_poses_stay_the_odometry():
    gt = np.stack([yaw_pose(0.0, [x, 0.0, 0.0]) for x in np.arange(0.0, 200.0, 1.0)])
    odometry = drifting_odometry(gt, yaw_bias=1e-3, rng=np.random.default_rng(2))
    bound = perfect_loop_poses(gt, odometry, np.arange(len(gt)) * 0.1, list(range(0, len(gt), 3)))
    assert bound.loops == [] and bound.rejected == []
    np.testing.assert_allclose(bound.poses, odometry, atol=1e-6)


def test_mismatched_inputs_are_refused():
    gt = square_laps(1, side=100.0)
    with pytest.raises(PoseMismatchError, match="odometry poses"):
        perfect_loop_poses(gt, gt[:-1], np.arange(len(gt)) * 0.1, [0, 3])
    with pytest.raises(PoseMismatchError, match="keyframe frames"):
        perfect_loop_poses(gt, gt, np.arange(len(gt)) * 0.1, [0, len(gt)])


def test_the_runs_gravity_factors_join_the_reference_graph():
    # One 400 m lap, the odometry pitching 0.01 deg per metre (KISS-ICP's VLP-16 tilt drift): loops at the lap's
    # end alone leave the height of its middle off; the run's measured up (here the true one) removes most of it.
    from scipy.spatial.transform import Rotation

    from loopclosure.closer import LoopCloser

    gt = square_laps(1, side=100.0)
    pitch = np.eye(4)
    pitch[:3, :3] = Rotation.from_euler("y", np.radians(0.01)).as_matrix()
    odometry = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:], strict=True):
        odometry.append(odometry[-1] @ invert(a) @ b @ pitch)
    odometry = np.stack(odometry)
    stamps = np.arange(len(gt)) * 0.1
    keyframes = list(range(0, len(gt), 4))
    config = LoopCloser("scancontext").graph.config  # the loop closer's, gravity factors on
    up = {k: (gt[f][:3, :3].T @ [0.0, 0.0, 1.0], np.radians(0.3) ** 2 * np.eye(3)) for k, f in enumerate(keyframes)}
    plain = perfect_loop_poses(gt, odometry, stamps, keyframes)
    held = perfect_loop_poses(gt, odometry, stamps, keyframes, config, gravity=up)
    height = {name: np.abs(b.poses[:, 2, 3] - gt[:, 2, 3]).max() for name, b in (("plain", plain), ("held", held))}
    assert height["plain"] > 1.0 and height["held"] < 0.3 * height["plain"]
    np.testing.assert_allclose(held.poses[0], odometry[0], atol=1e-9)  # in the odometry's first frame
