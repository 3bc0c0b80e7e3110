import numpy as np
import pytest
from _loop_world import ate, closed_drive, drive

from loopclosure.closer import LoopCloser, LoopCloserConfig
from odometry.base.errors import ConfigError, DataError, NonFiniteError
from odometry.base.geometry import invert, rotation_angle


def relative_error(con, gt):
    true = invert(gt[con.match_id]) @ gt[con.query_id]
    E = invert(true) @ con.relative_pose
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E)))


def test_accepted_loops_are_true_and_lower_the_ate():
    closer, gt, odo, _, _ = closed_drive()
    accepted = [c for c in closer.constraints if c.accepted]
    assert len(accepted) >= 3
    for con in accepted:
        t_err, r_err = relative_error(con, gt)
        assert t_err < 0.2 and r_err < 1.0, (con.query_id, con.match_id)
        assert np.linalg.eigvalsh(con.information).min() > 0
    poses = closer.optimized_poses()
    est = np.array([poses[i] for i in range(len(gt))])
    assert ate(gt, est) < 0.3 * ate(gt, odo)
    # every tried candidate is recorded, with a reason when rejected
    assert all(c.reason == "accepted" for c in accepted)
    assert all(c.reason for c in closer.constraints if not c.accepted)


def test_keyframes_and_returned_constraints():
    closer, gt, odo, scans, returned = closed_drive()
    assert [c for calls in returned for c in calls] == [c for c in closer.constraints if c.accepted]
    assert all(c.query_id == i for i, calls in enumerate(returned) for c in calls)
    kf = closer.keyframes[5]
    assert kf.points is None and kf.descriptor.shape == (closer.descriptor.dim,)
    assert 0 < len(kf.cloud) < len(scans[5])
    np.testing.assert_allclose(kf.travelled, np.linalg.norm(np.diff(odo[:6, :3, 3], axis=0), axis=1).sum())
    np.testing.assert_array_equal(closer.describe(scans[5]), kf.descriptor)


def test_no_revisit_gives_no_loop_and_the_odometry():
    gt, odo, scans = drive()
    plain = LoopCloser("scancontext", LoopCloserConfig(gravity={"enabled": False}))
    held = LoopCloser("scancontext", LoopCloserConfig(gravity={"drift_gate_deg": 0}))  # gravity factors from the start
    for i in range(20):  # less than one lap
        assert plain.add_keyframe(i, scans[i], None, odo[i], stamp=float(i)) == []
        assert held.add_keyframe(i, scans[i], None, odo[i], stamp=float(i)) == []
    poses = plain.optimized_poses()
    np.testing.assert_allclose(np.array([poses[i] for i in range(20)]), odo[:20], atol=1e-6)
    # This odometry's roll and pitch are right: the gravity factors leave it within their noise.
    held_poses = np.array([held.optimized_poses()[i] for i in range(20)])
    assert np.abs(held_poses[:, :3, 3] - odo[:20, :3, 3]).max() < 0.15
    assert np.degrees(np.arccos(np.clip(held_poses[:, 2, 2], -1, 1))).max() < 0.3
    assert sum(f.kind == "gravity" for f in held.graph.active_factors) == 20


def test_empty_and_far_scans_keep_the_graph_going():
    gt, odo, scans = drive()
    closer = LoopCloser("scancontext")
    closer.add_keyframe(0, scans[0], None, odo[0])
    assert closer.add_keyframe(1, np.zeros((0, 3)), None, odo[1]) == []
    far = np.random.default_rng(0).uniform(500, 600, (300, 3))  # every return beyond Scan Context's range
    assert closer.add_keyframe(2, far, None, odo[2]) == []
    closer.add_keyframe(3, scans[3], None, odo[3])
    assert closer.keyframes[1].descriptor is None and closer.keyframes[2].descriptor is None
    assert set(closer.optimized_poses()) == {0, 1, 2, 3}


def test_bad_input_raises_naming_the_keyframe():
    gt, odo, scans = drive()
    closer = LoopCloser("scancontext")
    bad = scans[0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteError, match="frame 7"):
        closer.add_keyframe(7, bad, None, odo[0])
    with pytest.raises(DataError, match="intensity"):
        closer.add_keyframe(7, scans[0], np.zeros(3), odo[0])
    closer.add_keyframe(7, scans[0], None, odo[0])
    with pytest.raises(DataError, match="already"):
        closer.add_keyframe(7, scans[0], None, odo[0])


def test_localize_a_scan_against_the_map():
    closer, gt, _, scans, _ = closed_drive()
    # the second-lap scan of keyframe 35 relocalised in the map: the map frame is the optimised one
    result = closer.localize(scans[35])
    assert result is not None
    poses = closer.optimized_poses()
    expected = poses[result.match_id] @ invert(gt[result.match_id]) @ gt[35]
    E = invert(expected) @ result.pose
    assert np.linalg.norm(E[:3, 3]) < 0.2 and np.degrees(rotation_angle(E)) < 1.0
    assert result.inlier_ratio > closer.config.verifier.min_inlier_ratio
    assert closer.localize(np.zeros((0, 3))) is None


def test_config_yaml_round_trip_and_errors(tmp_path):
    config = LoopCloserConfig()
    config.detector.top_k = 7
    config.posegraph.robust_kernel = "huber"
    path = tmp_path / "loop.yaml"
    path.write_text(config.to_yaml())
    loaded = LoopCloserConfig.from_yaml(path)
    assert loaded == config
    assert "exclude_recent_m" in path.read_text()
    path.write_text("detector:\n  top_k: -1\n")
    with pytest.raises(ConfigError, match="loop.yaml"):
        LoopCloserConfig.from_yaml(path)
    path.write_text("detector:\n  no_such_option: 1\n")
    with pytest.raises(ConfigError):
        LoopCloserConfig.from_yaml(path)
    # every field documents its default
    for section in (config.detector, config.verifier, config.posegraph):
        for name, field in type(section).model_fields.items():
            assert field.description, name


@pytest.fixture(scope="module")
def sim_town():
    """Keyframes of a 500 m sim:town drive (VLP-16, deskewed as a front end would): dense around the first
    revisit and the place it revisits, sparse elsewhere, so that the test stays short."""
    datasets = pytest.importorskip("odometry.datasets")
    pytest.importorskip("odometry.sim")
    from odometry.base.geometry import cumulative_distance

    seq = datasets.open_sequence("sim:town?seed=1&sensor=vlp16&length_m=500&deskewed=1")
    xyz, travelled = seq.gt_poses[:, :3, 3], cumulative_distance(seq.gt_poses)
    gap = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    revisit = (gap < 4.0) & (travelled[:, None] - travelled[None] > 50.0)
    assert revisit.any(), "sim:town no longer revisits within 500 m"
    query = int(np.argmax(revisit.any(axis=1)))
    match = int(np.argmax(revisit[query]))
    end = min(len(seq), query + 80)
    dense = np.r_[max(0, match - 40) : match + 40 : 8, query - 8 : end : 8]
    frames = np.unique(np.r_[0:end:25, dense])
    return seq, frames


def test_sim_town_loops_are_true_revisits_and_lower_the_ate(sim_town):
    from _loop_world import drifting_odometry

    seq, frames = sim_town
    gt = seq.gt_poses[frames]
    odo = drifting_odometry(gt, yaw_bias=0.002, scale=1.01, seed=1)  # about 1% drift
    closer = LoopCloser("scancontext", sensor=seq.sensor)
    for k, i in enumerate(frames):
        frame = seq[int(i)]
        closer.add_keyframe(k, frame.points, frame.intensity, odo[k], stamp=frame.stamp, frame_index=int(i))
    accepted = [c for c in closer.constraints if c.accepted]
    assert accepted
    for con in accepted:  # no false positive: each accepted loop's relative pose is the true one
        t_err, r_err = relative_error(con, gt)
        assert t_err < 0.5 and r_err < 2.0, (con.query_id, con.match_id, t_err, r_err)
    poses = closer.optimized_poses()
    # one revisited stretch: it halves the ATE here (2.5 m -> 1.1 m when written); the rest of the drive keeps drift
    assert ate(gt, np.array([poses[k] for k in range(len(frames))])) < 0.7 * ate(gt, odo)


def test_covariance_gate_in_the_closer():
    gt, odo, scans = drive()
    config = LoopCloserConfig()
    config.detector.gate = "covariance"
    closer = LoopCloser("scancontext", config)
    for i in range(len(gt)):
        closer.add_keyframe(i, scans[i], None, odo[i], stamp=float(i))
    accepted = [c for c in closer.constraints if c.accepted]
    assert accepted and all(relative_error(c, gt)[0] < 0.2 for c in accepted)


def test_covariance_gate_needs_isam2():
    config = LoopCloserConfig()
    config.detector.gate, config.posegraph.optimizer = "covariance", "gnc"
    with pytest.raises(ConfigError, match="isam2"):
        LoopCloser("scancontext", config)


def test_faiss_backend_finds_the_same_loops():
    exact = closed_drive()[0]
    config = LoopCloserConfig()
    config.detector.backend = "faiss"
    closer = LoopCloser("scancontext", config)
    gt, odo, scans = drive()
    for i in range(len(gt)):
        closer.add_keyframe(i, scans[i], None, odo[i], stamp=float(i))
    pairs = [(c.query_id, c.match_id, c.accepted) for c in closer.constraints]
    assert pairs == [(c.query_id, c.match_id, c.accepted) for c in exact.constraints]
