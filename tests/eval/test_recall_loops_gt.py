"""Loop PR metrics and ground truth against brute force and scikit-learn."""

import json

import numpy as np
import pytest

from eval.groundtruth import (
    LoopParams,
    RetrievalParams,
    load_ground_truth,
    loop_ground_truth,
    neighbours_within,
    retrieval_ground_truth,
    save_ground_truth,
)
from eval.metrics.loops import (
    LoopQueries,
    RevisitParams,
    binary_pr_curve,
    distance_pr_curve,
    loop_detection_curve,
    recall_at_1,
    revisit_windows,
    score_closures,
)
from odometry.base.errors import DataError, FileFormatError
from odometry.base.geometry import invert, yaw_pose


def test_binary_pr_curve_equals_sklearn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(3)
    labels = rng.random(300) < 0.3
    scores = np.round(labels * 0.6 + rng.normal(size=300), 1)  # rounding creates ties
    curve = binary_pr_curve(scores, labels)
    precision, recall, thresholds = metrics.precision_recall_curve(labels, scores)
    np.testing.assert_allclose(curve.thresholds, thresholds)
    np.testing.assert_allclose(curve.precision, precision[:-1])
    np.testing.assert_allclose(curve.recall, recall[:-1])
    assert curve.average_precision == pytest.approx(metrics.average_precision_score(labels, scores))
    f1 = 2 * precision * recall / np.maximum(precision + recall, 1e-300)
    assert curve.f1max == pytest.approx(f1.max())


def _random_loop_queries(count=400, seed=5):
    rng = np.random.default_rng(seed)
    match_distance = rng.choice([0.5, 2.0, 10.0, 30.0, 80.0], size=count)
    distance = np.round(match_distance / 40 + rng.random(count), 2)
    has_revisit = (match_distance <= 3.0) | (rng.random(count) < 0.3)
    return LoopQueries(np.arange(count), np.zeros(count, int), distance, match_distance, has_revisit)


def test_loop_detection_curve_equals_a_threshold_sweep():
    queries = _random_loop_queries()
    curve = loop_detection_curve(queries)
    best_f1, steps, previous_recall = 0.0, [], 0.0
    for tau in np.unique(queries.distance):
        detected = queries.distance <= tau
        tp = np.sum(detected & (queries.match_distance <= 3.0))
        fp = np.sum(detected & (queries.match_distance > 20.0))
        fn = np.sum(~detected & queries.has_revisit)
        p = tp / (tp + fp) if tp + fp else 1.0
        r = tp / (tp + fn)
        best_f1 = max(best_f1, 2 * p * r / (p + r) if p + r else 0.0)
        steps.append((r - previous_recall) * p)
        previous_recall = r
    assert curve.f1max == pytest.approx(best_f1)
    assert curve.average_precision == pytest.approx(sum(steps))
    assert 0.2 < curve.f1max < 1.0
    revisit = queries.has_revisit
    assert recall_at_1(queries) == pytest.approx(np.mean(queries.match_distance[revisit] <= 3.0) * 100)


def test_loop_detection_curve_rejects_empty_input():
    empty = LoopQueries(*(np.zeros(0) for _ in range(4)), np.zeros(0, bool))
    with pytest.raises(DataError, match="exclusion window"):
        loop_detection_curve(empty)
    no_revisit = LoopQueries(np.arange(3), np.zeros(3, int), np.ones(3), np.full(3, 50.0), np.zeros(3, bool))
    with pytest.raises(DataError, match="revisit"):
        loop_detection_curve(no_revisit)


def _out_and_back(step=1.0, length=200.0, lane=4.0):
    """Drive ``length`` m east, turn, and drive back west in the other lane ``lane`` m to the north."""
    out = [yaw_pose(0.0, [x, 0.0, 0.0]) for x in np.arange(0.0, length, step)]
    back = [yaw_pose(np.pi, [x, lane, 0.0]) for x in np.arange(length, -step / 2, -step)]
    return np.stack(out + back)


def test_revisit_windows_against_brute_force():
    gt = _out_and_back()
    params = RevisitParams(radius_m=5.0, exclude_recent_m=30.0, window_m=20.0)
    windows = revisit_windows(gt, params)
    positions = gt[:, :3, 3]
    travelled = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    revisit = np.array(
        [
            any(
                travelled[m] <= travelled[q] - 30.0 and np.linalg.norm(positions[q] - positions[m]) <= 5.0
                for m in range(q)
            )
            for q in range(len(gt))
        ]
    )
    covered = np.zeros(len(gt), bool)
    for first, last in windows:
        covered[first : last + 1] = True
        assert travelled[last] - travelled[first] <= 20.0
    assert covered.tolist() == revisit.tolist() and revisit.sum() > 150
    # Windows of one stretch follow each other and are as long as the limit allows.
    assert np.all(windows[1:, 0] == windows[:-1, 1] + 1)
    assert np.all(np.diff(windows[:-1], axis=1).ravel() == 20)  # 1 m steps: 21 frames span 20 m
    assert len(revisit_windows(gt, RevisitParams(radius_m=3.0))) == 0  # the other lane is 4 m away


def test_score_closures_judges_by_relative_pose_and_counts_missed_revisits():
    gt = _out_and_back()
    windows = revisit_windows(gt)
    # The return leg (frames 200..400) passes frame 600 - q of the first: a loop across the road each time.
    query, match = np.array([250, 330, 390, 360]), np.array([150, 70, 10, 40])
    claimed = np.stack([invert(gt[m]) @ gt[q] for q, m in zip(query, match, strict=True)])
    claimed[1] = claimed[1] @ yaw_pose(0.0, [0.05, -0.1, 0.0])  # a right loop, a few cm off
    claimed[3] = claimed[3] @ yaw_pose(np.radians(15.0))  # a wrong one: off by 15 deg
    scores = score_closures(gt, query, match, claimed)
    assert (scores["accepted"], scores["true"], scores["false"]) == (4, 3, 1)
    assert scores["precision"] == pytest.approx(0.75)
    closed = {k for k, (a, b) in enumerate(windows) for q in query[:3] if a <= q <= b}
    assert len(closed) == 3 and scores["revisits"] == len(windows)
    assert scores["missed_revisits"] == len(windows) - 3
    assert scores["max_rotation_error_deg"] == pytest.approx(15.0)
    assert np.linalg.norm(gt[250, :3, 3] - gt[150, :3, 3]) > 3.0  # "true" says nothing about how near
    none = score_closures(gt, [], [], np.zeros((0, 4, 4)))
    assert none["accepted"] == 0 and none["missed_revisits"] == len(windows) and np.isnan(none["precision"])


def test_distance_pr_curve_thresholds_are_distances():
    distances = np.array([0.1, 0.2, 0.3, 0.5, 0.9])
    labels = np.array([True, True, False, True, False])
    curve = distance_pr_curve(distances, labels)
    np.testing.assert_allclose(curve.thresholds, distances)
    assert curve.f1max_threshold == pytest.approx(0.5) and curve.f1max == pytest.approx(6 / 7)
    scored = binary_pr_curve(-distances, labels)
    assert curve.average_precision == pytest.approx(scored.average_precision)


def test_retrieval_ground_truth_matches_brute_force(tmp_path):
    rng = np.random.default_rng(7)
    database, queries = rng.uniform(0, 200, (300, 2)), rng.uniform(0, 200, (50, 2))
    gt = retrieval_ground_truth(database, queries, RetrievalParams(positive_radius=10.0, non_negative_radius=25.0))
    dist = np.linalg.norm(queries[:, None] - database[None], axis=2)
    for i in range(len(queries)):
        np.testing.assert_array_equal(gt.positives[i], np.flatnonzero(dist[i] <= 10.0))
        np.testing.assert_array_equal(gt.non_negatives[i], np.flatnonzero(dist[i] <= 25.0))
    assert 0 < gt.evaluated < len(queries)
    for suffix in (".json", ".npz"):
        back = load_ground_truth(save_ground_truth(tmp_path / f"gt{suffix}", gt))
        assert back.params == gt.params and back.database_size == 300
        assert all(np.array_equal(a, b) for a, b in zip(back.positives, gt.positives, strict=True))


def _figure_eight(count=400, speed=1.0):
    """A route that passes its start twice: frames ~0 and ~count/2 and ~count-1 are the same place."""
    t = np.linspace(0, 2 * np.pi, count)
    return np.column_stack([60 * np.sin(t), 30 * np.sin(2 * t), np.zeros(count)]), np.arange(count) / speed


def test_loop_ground_truth_matches_brute_force(tmp_path):
    positions, stamps = _figure_eight()
    params = LoopParams(revisit_radius=3.0, exclusion_s=30.0)
    gt = loop_ground_truth(positions, stamps, params)
    expected = {
        (q, m)
        for q in range(len(positions))
        for m in range(len(positions))
        if stamps[m] <= stamps[q] - 30.0 and np.linalg.norm(positions[q] - positions[m]) <= 3.0
    }
    assert {tuple(p) for p in gt.pairs} == expected and len(expected) > 0
    for q in (0, 29, 30, 31, 399):
        assert gt.candidate_end[q] == np.sum(stamps <= stamps[q] - 30.0)
    by_distance = loop_ground_truth(positions, stamps, LoopParams(exclusion_s=0, exclusion_m=100.0))
    travelled = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    assert by_distance.candidate_end[250] == np.sum(travelled <= travelled[250] - 100.0)
    back = load_ground_truth(save_ground_truth(tmp_path / "loops.npz", gt))
    np.testing.assert_array_equal(back.pairs, gt.pairs)
    assert back.params == params


def test_loop_ground_truth_with_overlap_criterion():
    positions, stamps = _figure_eight(120)
    plain = loop_ground_truth(positions, stamps)
    allowed = {tuple(p) for p in plain.pairs[::2]}
    strict = loop_ground_truth(
        positions, stamps, LoopParams(min_overlap=0.5), overlap=lambda q, m: 1.0 if (q, m) in allowed else 0.0
    )
    assert {tuple(p) for p in strict.pairs} == allowed
    with pytest.raises(DataError, match="overlap function"):
        loop_ground_truth(positions, stamps, LoopParams(min_overlap=0.5))


def test_ground_truth_files_with_wrong_layout_raise(tmp_path):
    positions, stamps = _figure_eight(50)
    path = save_ground_truth(tmp_path / "loops.json", loop_ground_truth(positions, stamps))
    body = json.loads(path.read_text())
    body["schema"] = 99
    (tmp_path / "future.json").write_text(json.dumps(body))
    with pytest.raises(FileFormatError, match="schema 99"):
        load_ground_truth(tmp_path / "future.json")
    del body["arrays"]["pairs"]
    body["schema"] = 1
    (tmp_path / "broken.json").write_text(json.dumps(body))
    with pytest.raises(FileFormatError, match="missing array 'pairs'"):
        load_ground_truth(tmp_path / "broken.json")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match="junk.npz"):
        load_ground_truth(tmp_path / "junk.npz")
    with pytest.raises(DataError, match="holds no position"):
        neighbours_within(np.zeros((0, 3)), np.zeros((2, 3)), 1.0)
