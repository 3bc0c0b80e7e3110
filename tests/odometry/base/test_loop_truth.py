"""The one definition of a true loop: its relative pose agrees with the ground truth's (odometry.base.loop_truth)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from odometry.base.errors import PoseMismatchError
from odometry.base.geometry import invert, make_pose, yaw_pose
from odometry.base.loop_truth import TRUE_LOOP_ROTATION_DEG, TRUE_LOOP_TRANSLATION_M, loop_truth


def _perturb(pose: np.ndarray, translation=(0.0, 0.0, 0.0), rotvec_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``pose`` followed by a small motion in its own frame."""
    delta = make_pose(Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix(), np.asarray(translation, float))
    return pose @ delta


def _judge(gt_match, gt_query, claimed, **thresholds):
    return loop_truth(np.stack([gt_match, gt_query]), [1], [0], claimed[None], **thresholds)


def test_a_right_loop_between_opposite_lanes_is_true():
    # Driving back along the other lane: 6.5 m across the road and turned 180 deg.
    match = yaw_pose(0.3, [100.0, 40.0, 2.0])
    query = match @ yaw_pose(np.pi, [4.0, 6.5, 0.05])
    truth = invert(match) @ query
    claimed = _perturb(truth, translation=(0.08, -0.15, 0.02), rotvec_deg=(0.1, -0.2, 0.6))
    judged = _judge(match, query, claimed)
    assert bool(judged.true[0]) and judged.false_count == 0
    assert judged.gt_distance_m[0] == pytest.approx(np.hypot(4.0, 6.5), abs=0.01)  # far beyond a 3 m radius
    assert judged.translation_error_m[0] == pytest.approx(np.linalg.norm([0.08, -0.15, 0.02]))
    assert judged.rotation_error_deg[0] == pytest.approx(np.linalg.norm([0.1, -0.2, 0.6]), rel=1e-6)


@pytest.mark.parametrize(
    "translation, rotvec_deg",
    [
        ((3.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # slid along a corridor
        ((0.0, 0.0, 0.0), (0.0, 0.0, 20.0)),  # the wrong yaw hypothesis
        ((0.0, 0.0, 0.0), (0.0, 0.0, 180.0)),  # matched the wrong way round
    ],
)
def test_a_wrong_relative_pose_between_close_poses_is_false(translation, rotvec_deg):
    match = yaw_pose(1.0, [10.0, -5.0, 0.0])
    query = match @ yaw_pose(0.02, [0.5, 0.1, 0.0])  # the same place, half a metre on
    claimed = _perturb(invert(match) @ query, translation, rotvec_deg)
    judged = _judge(match, query, claimed)
    assert not judged.true[0] and judged.false_count == 1
    assert judged.gt_distance_m[0] < 1.0


def test_each_threshold_alone_decides_and_the_boundary_is_true():
    match, query = np.eye(4), yaw_pose(0.5, [2.0, 1.0, 0.0])
    truth = invert(match) @ query
    t, r = TRUE_LOOP_TRANSLATION_M, TRUE_LOOP_ROTATION_DEG
    cases = {
        "translation at the limit": (_perturb(truth, (0.0, t - 1e-9, 0.0)), True),
        "translation past it": (_perturb(truth, (0.0, t + 1e-3, 0.0)), False),
        "rotation at the limit": (_perturb(truth, rotvec_deg=(r - 1e-6, 0.0, 0.0)), True),
        "rotation past it, translation exact": (_perturb(truth, rotvec_deg=(0.0, r + 0.01, 0.0)), False),
        "both just inside": (_perturb(truth, (0.0, 0.0, 0.99 * t), (0.0, 0.0, 0.99 * r)), True),
    }
    claimed = np.stack([pose for pose, _ in cases.values()])
    judged = loop_truth(np.stack([match, query]), np.ones(len(cases), int), np.zeros(len(cases), int), claimed)
    assert judged.true.tolist() == [expected for _, expected in cases.values()]
    # Tighter thresholds of the caller's own.
    strict = loop_truth(np.stack([match, query]), [1], [0], cases["both just inside"][0][None], 0.5, 1.0)
    assert not strict.true[0] and strict.thresholds() == {"translation_m": 0.5, "rotation_deg": 1.0}


def test_the_verdict_does_not_depend_on_the_world_frame():
    rng = np.random.default_rng(3)
    gt = np.stack([yaw_pose(a, [x, y, 0.0]) for a, x, y in rng.uniform(-50, 50, (40, 3))])
    query, match = rng.integers(20, 40, 25), rng.integers(0, 20, 25)
    pairs = list(zip(query, match, strict=True))
    claimed = np.stack([_perturb(invert(gt[m]) @ gt[q], rng.normal(0, 0.8, 3), rng.normal(0, 4, 3)) for q, m in pairs])
    world = make_pose(Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), [1e3, -2e3, 50.0])
    a = loop_truth(gt, query, match, claimed)
    b = loop_truth(world @ gt, query, match, claimed)
    np.testing.assert_allclose(a.translation_error_m, b.translation_error_m, atol=1e-9)
    np.testing.assert_allclose(a.rotation_error_deg, b.rotation_error_deg, atol=1e-6)
    assert a.true.tolist() == b.true.tolist() and 0 < a.true.sum() < len(a)  # the draws fall on both sides
    # Against an independent computation of the same error (scipy's rotation magnitude).
    for k, (q, m) in enumerate(pairs):
        error = np.linalg.solve(invert(gt[m]) @ gt[q], claimed[k])
        assert a.rotation_error_deg[k] == pytest.approx(Rotation.from_matrix(error[:3, :3]).magnitude() * 180 / np.pi)
        assert a.translation_error_m[k] == pytest.approx(np.linalg.norm(error[:3, 3]))


def test_no_loop_and_bad_input():
    gt = np.stack([np.eye(4)] * 3)
    empty = loop_truth(gt, [], [], np.zeros((0, 4, 4)))
    assert len(empty) == 0 and empty.false_count == 0
    with pytest.raises(PoseMismatchError, match="frame 3"):
        loop_truth(gt, [3], [0], np.eye(4)[None])
    with pytest.raises(PoseMismatchError, match="frame -1"):
        loop_truth(gt, [1], [-1], np.eye(4)[None])
    with pytest.raises(PoseMismatchError, match="2 query frames"):
        loop_truth(gt, [1, 2], [0], np.eye(4)[None])
    with pytest.raises(PoseMismatchError, match="NaN"):
        loop_truth(gt, [1], [0], np.full((1, 4, 4), np.nan))
    with pytest.raises(PoseMismatchError, match="positive"):
        loop_truth(gt, [1], [0], np.eye(4)[None], translation_m=0.0)
    with pytest.raises(PoseMismatchError, match="stack"):
        loop_truth(np.eye(4), [0], [0], np.eye(4)[None])
