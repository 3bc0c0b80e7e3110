"""Trajectory metrics against evo, kiss-icp and a direct re-statement of the KITTI devkit."""

import copy

import numpy as np
import pytest

from odometry.base.errors import PoseMismatchError
from odometry.base.geometry import yaw_pose
from odometry.base.pose_files import read_kitti_poses
from odometry.base.trajectory_metrics import ate, kitti_segment_error, rpe

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo import main_ape, main_rpe  # noqa: E402
from evo.core import sync  # noqa: E402
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402

ESTIMATES = ("ORB", "SPTAM")


@pytest.fixture(scope="module")
def kitti00(test_data):
    folder = test_data / "kitti_estimates"
    gt = read_kitti_poses(folder / "KITTI_00_gt.txt")
    stamps = np.loadtxt(folder / "KITTI_00_gt_times.txt")
    estimates = {name: read_kitti_poses(folder / f"KITTI_00_{name}.txt") for name in ESTIMATES}
    return gt, stamps, estimates


def _evo_pair(gt, est, stamps):
    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    traj = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    return sync.associate_trajectories(ref, traj, max_diff=0.01)


def _evo_ape(ref, est, relation, align):
    kwargs = {"align": align in ("se3", "sim3"), "correct_scale": align == "sim3", "align_origin": align == "origin"}
    return main_ape.ape(copy.deepcopy(ref), copy.deepcopy(est), relation, **kwargs).stats


@pytest.mark.parametrize("name", ESTIMATES)
@pytest.mark.parametrize("align", ["se3", "sim3", "origin"])
def test_ate_equals_evo_ape(kitti00, name, align):
    gt, stamps, estimates = kitti00
    ref, est = _evo_pair(gt, estimates[name], stamps)
    ours = ate(gt, estimates[name], align, gt_stamps=stamps, est_stamps=stamps)
    expected = _evo_ape(ref, est, evo_metrics.PoseRelation.translation_part, align)
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[key] == pytest.approx(expected[key], abs=1e-6), key
    if align == "se3":  # evo's per-pose rotation angles are slow; the rotation part is alignment-independent code
        rotation = _evo_ape(ref, est, evo_metrics.PoseRelation.rotation_angle_deg, align)
        assert ours["rotation_rmse_deg"] == pytest.approx(rotation["rmse"], abs=1e-6)
    assert ours["poses"] == len(gt)
    assert ours["rmse"] > 0.5  # real estimates drift: a zero here would mean nothing was compared


@pytest.mark.parametrize("name", ESTIMATES)
@pytest.mark.parametrize(("delta", "unit"), [(1, "frames"), (10, "frames"), (100.0, "m")])
def test_rpe_equals_evo_rpe(kitti00, name, delta, unit):
    gt, stamps, estimates = kitti00
    ref, est = _evo_pair(gt, estimates[name], stamps)
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    ours = rpe(gt, estimates[name], delta, unit, gt_stamps=stamps, est_stamps=stamps)
    relation = evo_metrics.PoseRelation.translation_part
    expected = main_rpe.rpe(copy.deepcopy(ref), copy.deepcopy(est), relation, delta=delta, delta_unit=evo_unit)
    for key in ("rmse", "mean", "median", "max"):
        assert ours[key] == pytest.approx(expected.stats[key], abs=1e-6), key
    assert ours["pairs"] == len(expected.np_arrays["error_array"])
    if delta != 1:  # evo's rotation angles of 4540 pairs are slow; the longer deltas cover the same code
        relation = evo_metrics.PoseRelation.rotation_angle_deg
        angle = main_rpe.rpe(ref, est, relation, delta=delta, delta_unit=evo_unit)
        assert ours["rotation_rmse_deg"] == pytest.approx(angle.stats["rmse"], abs=1e-6)


def test_rpe_sim3_equals_evo(kitti00):
    gt, stamps, estimates = kitti00
    ref, est = _evo_pair(gt, estimates["ORB"], stamps)
    ours = rpe(gt, estimates["ORB"], 10, "frames", align="sim3")
    expected = main_rpe.rpe(
        ref,
        est,
        evo_metrics.PoseRelation.translation_part,
        delta=10,
        delta_unit=evo_metrics.Unit.frames,
        align=True,
        correct_scale=True,
    )
    assert ours["rmse"] == pytest.approx(expected.stats["rmse"], abs=1e-6)


def _devkit_sequence_error(gt, est):
    """calcSequenceErrors of the KITTI devkit, loop for loop: an independent reference for the vectorised one."""
    lengths = [100, 200, 300, 400, 500, 600, 700, 800]
    dist = [0.0]
    for i in range(1, len(gt)):
        dist.append(dist[i - 1] + float(np.linalg.norm(gt[i - 1][:3, 3] - gt[i][:3, 3])))
    t_errors, r_errors = [], []
    for first in range(0, len(gt), 10):
        for length in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(delta_est) @ delta_gt
            d = 0.5 * (err[0, 0] + err[1, 1] + err[2, 2] - 1.0)
            r_errors.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errors.append(np.linalg.norm(err[:3, 3]) / length)
    return 100 * np.mean(t_errors), np.degrees(np.mean(r_errors)) * 100, len(t_errors)


@pytest.mark.parametrize("name", ESTIMATES)
def test_kitti_segment_error_equals_devkit_and_kiss_icp(kitti00, name):
    from kiss_icp.metrics import sequence_error

    gt, _, estimates = kitti00
    # Every 4th pose keeps the pure-Python devkit loop fast; the segment logic is the same at any rate.
    gt, est = gt[::4], estimates[name][::4]
    ours = kitti_segment_error(gt, est)
    t_pct, r_deg, count = _devkit_sequence_error(gt, est)
    assert ours["segments"] == count > 100
    assert ours["t_pct"] == pytest.approx(t_pct, rel=1e-9)
    assert ours["r_deg_per_100m"] == pytest.approx(r_deg, rel=1e-9)
    kiss_t, kiss_r = sequence_error(gt, est)
    # kiss-icp returns float32 and converts radians with 180 / 3.14 per metre.
    assert ours["t_pct"] == pytest.approx(kiss_t, rel=1e-5)
    assert ours["r_deg_per_100m"] == pytest.approx(kiss_r * 100 * 3.14 / np.pi, rel=1e-5)
    assert sum(v["segments"] for v in ours["per_length"].values()) == count


def _loop_trajectory(count=200, radius=30.0):
    angles = np.linspace(0, 2 * np.pi, count)
    poses = np.stack(
        [yaw_pose(a + np.pi / 2, [radius * np.cos(a), radius * np.sin(a), 0.1 * np.sin(3 * a)]) for a in angles]
    )
    return poses


def test_ate_alignment_removes_rigid_and_similarity_transforms():
    gt = _loop_trajectory()
    offset = yaw_pose(0.7, [5.0, -3.0, 1.0])
    moved = offset @ gt
    assert ate(gt, moved, "se3")["rmse"] < 1e-9
    assert ate(gt, moved, "origin")["rmse"] < 1e-9
    assert ate(gt, moved, "none")["rmse"] > 1.0
    scaled = gt.copy()
    scaled[:, :3, 3] *= 0.5
    sim = ate(gt, offset @ scaled, "sim3")
    assert sim["rmse"] < 1e-9
    assert sim["scale"] == pytest.approx(2.0)
    assert ate(gt, offset @ scaled, "se3")["rmse"] > 1.0


def test_rpe_by_metres_uses_travelled_distance():
    gt = _loop_trajectory()
    noisy = gt.copy()
    noisy[:, 0, 3] += np.random.default_rng(0).normal(0, 0.05, len(gt))
    result = rpe(gt, noisy, 10.0, "m", pairs_from_reference=True)
    step = 2 * np.pi * 30 / (len(gt) - 1)
    assert result["pairs"] == int((len(gt) - 1) // int(np.ceil(10.0 / step - 1e-9)))
    assert 0 < result["rmse"] < 0.2


def test_different_lengths_without_stamps_raise():
    gt = _loop_trajectory()
    with pytest.raises(PoseMismatchError, match="different lengths"):
        ate(gt, gt[:-5])
    with pytest.raises(PoseMismatchError, match="different lengths"):
        kitti_segment_error(gt, gt[:-1])


def test_stamps_that_do_not_associate_raise():
    gt = _loop_trajectory()
    stamps = np.arange(len(gt)) * 0.1
    with pytest.raises(PoseMismatchError, match="do not share a clock"):
        ate(gt, gt, gt_stamps=stamps, est_stamps=stamps + 1000.0)
    with pytest.raises(PoseMismatchError, match="stamps for"):
        ate(gt, gt, gt_stamps=stamps[:-1], est_stamps=stamps)


def test_stamps_associate_a_subsampled_estimate():
    gt = _loop_trajectory()
    stamps = np.arange(len(gt)) * 0.1
    result = ate(gt, gt[::2], gt_stamps=stamps, est_stamps=stamps[::2] + 0.003)
    assert result["poses"] == len(gt[::2])
    assert result["rmse"] < 1e-9


def test_bad_shapes_and_alignment_names_raise():
    gt = _loop_trajectory()
    with pytest.raises(PoseMismatchError, match=r"\(M, 4, 4\)"):
        ate(gt[:, :3, :], gt[:, :3, :])
    with pytest.raises(PoseMismatchError, match="unknown alignment"):
        ate(gt, gt, "affine")
    with pytest.raises(PoseMismatchError, match="degenerate"):
        ate(np.repeat(np.eye(4)[None], 10, axis=0), np.repeat(np.eye(4)[None], 10, axis=0), "se3")
