import numpy as np
import pytest
from _loop_world import scan, square_route, world

from loopclosure.descriptor import load_descriptor
from loopclosure.detector import DetectorConfig, LoopDetector
from loopclosure.types import Keyframe
from odometry.base.geometry import cumulative_distance


@pytest.fixture(scope="module")
def drive():
    """Scan Context keyframes of 1.25 laps of the synthetic square (side 32 m, one keyframe per 4 m)."""
    points, route = world(seed=1), square_route()
    rng = np.random.default_rng(0)
    sc = load_descriptor("scancontext")
    travelled = cumulative_distance(route)
    keyframes = []
    for i, pose in enumerate(route):
        cloud = scan(points, pose, rng)
        keyframes.append(Keyframe(i, i, float(i), pose, None, None, cloud, sc.describe(cloud), float(travelled[i])))
    return sc, keyframes


def detector_with(sc, keyframes, **config):
    detector = LoopDetector(sc, DetectorConfig(**config))
    for kf in keyframes:
        detector.add(kf)
    return detector


def positions_of(keyframes):
    return {kf.id: kf.pose[:3, 3] for kf in keyframes}


def test_revisit_is_the_best_candidate_and_recent_keyframes_are_excluded(drive):
    sc, kfs = drive
    query = kfs[33]  # back at (4, 0) after one lap: keyframe 1 is the same place
    detector = detector_with(sc, kfs[:33], exclude_recent_s=0.0, exclude_recent_m=30.0)
    cands = detector.candidates(query, positions_of(kfs))
    assert cands and cands[0].match_id == 1
    assert cands[0].descriptor_distance < 0.1
    assert abs(cands[0].yaw) < np.radians(10)
    # nothing within 30 travelled metres of the query (keyframes 26..32)
    assert all(query.travelled - kfs[c.match_id].travelled >= 30.0 for c in cands)
    ranked = [c.descriptor_distance for c in cands]
    assert ranked == sorted(ranked)
    assert len(cands) <= detector.config.max_candidates


def test_time_window_excludes_by_stamp(drive):
    sc, kfs = drive
    detector = detector_with(sc, kfs[:33], exclude_recent_s=40.0, exclude_recent_m=0.0, gate="none")
    cands = detector.candidates(kfs[33], None)
    assert all(33 - c.match_id >= 40 for c in cands)  # stamps are keyframe indices in seconds
    assert not cands or cands[0].match_id < 2


def test_descriptor_threshold_drops_candidates(drive):
    sc, kfs = drive
    loose = detector_with(sc, kfs[:33], max_descriptor_distance=1.0, top_k=20, max_candidates=20, gate="none")
    tight = detector_with(sc, kfs[:33], max_descriptor_distance=0.1, top_k=20, max_candidates=20, gate="none")
    all_cands = loose.candidates(kfs[33])
    few = tight.candidates(kfs[33])
    assert len(few) < len(all_cands)
    assert all(c.descriptor_distance <= 0.1 for c in few)
    assert {c.match_id for c in few} <= {c.match_id for c in all_cands}


def test_drift_gate_rejects_candidates_too_far_from_the_estimate(drive):
    sc, kfs = drive
    positions = positions_of(kfs)
    # the estimate of the query is 30 m off (e.g. a wrong guess): a 10 m + 1% radius cannot reach the revisit
    shifted = dict(positions)
    shifted[33] = positions[33] + np.array([0.0, -30.0, 0.0])
    gated = detector_with(sc, kfs[:33], gate="drift", gate_radius_m=10.0, gate_drift_per_m=0.01)
    assert gated.candidates(kfs[33], positions)[0].match_id == 1
    assert gated.candidates(kfs[33], shifted) == []
    # growing the radius with travelled distance (0.3 m per m over 132 m) lets it through again
    lenient = detector_with(sc, kfs[:33], gate="drift", gate_radius_m=10.0, gate_drift_per_m=0.3)
    assert lenient.candidates(kfs[33], shifted)[0].match_id == 1


def test_covariance_gate_uses_the_marginals(drive):
    sc, kfs = drive
    shifted = positions_of(kfs)
    shifted[33] = shifted[33] + np.array([0.0, -30.0, 0.0])
    detector = detector_with(sc, kfs[:33], gate="covariance", gate_radius_m=1.0)
    assert detector.candidates(kfs[33], shifted, lambda id: 0.5 * np.eye(3)) == []  # 30 m is > 20 sigma
    assert detector.candidates(kfs[33], shifted, lambda id: 100.0 * np.eye(3))[0].match_id == 1  # sigma 10 m


def test_undescribed_keyframes_are_skipped(drive):
    sc, kfs = drive
    detector = LoopDetector(sc)
    empty = Keyframe(99, 99, 0.0, np.eye(4), None, None, np.zeros((0, 3)), None)
    detector.add(empty)
    assert len(detector.index) == 0
    assert detector.candidates(empty) == []
