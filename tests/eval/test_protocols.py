"""Protocols (cross-session mean over pairs, KITTI split, loops) and their bad-input errors."""

import pickle

import numpy as np
import pytest

from eval.groundtruth import LoopParams, loop_ground_truth
from eval.protocols.kitti import KittiProtocol, evaluate_kitti, kitti_split, spatial_subsample
from eval.protocols.loops import best_candidates, evaluate_loops
from eval.protocols.pnv import Run, evaluate_pickles, evaluate_runs, load_pnv_pickles, pickle_positions
from loopclosure.recall import recall_at_n
from odometry.base.errors import DataError, FileFormatError


def _runs(count=3, size=60, seed=0):
    """Sessions over the same 2-D route; descriptors are noisy functions of position (so recall is partial)."""
    rng = np.random.default_rng(seed)
    route = np.column_stack([np.linspace(0, 300, size), np.zeros(size)])
    basis = rng.normal(size=(2, 16))
    runs = []
    for k in range(count):
        positions = route + rng.normal(scale=2.0, size=route.shape)
        descriptors = np.sin(positions @ basis / 30.0) + rng.normal(scale=0.3, size=(size, 16))
        runs.append(Run(f"s{k}", descriptors, positions))
    return runs


def test_cross_session_recall_is_the_mean_over_ordered_pairs():
    runs = _runs()
    result = evaluate_runs(runs, radius=10.0)
    expected_recall, expected_one = [], []
    for m, database in enumerate(runs):
        for n, queries in enumerate(runs):
            if m == n:
                continue
            dist = np.linalg.norm(queries.positions[:, None] - database.positions[None], axis=2)
            truth = [np.flatnonzero(row <= 10.0) for row in dist]
            pair = recall_at_n(database.descriptors, queries.descriptors, truth)
            expected_recall.append(pair.recall)
            expected_one.append(pair.one_percent)
    assert len(result.pairs) == 6  # 3 runs: every ordered pair of different runs, none of the same run
    np.testing.assert_allclose(result.recall, np.mean(expected_recall, axis=0))
    assert result.one_percent == pytest.approx(np.mean(expected_one))
    assert 0 < result.recall_at_1 < 100
    assert result.as_dict()["recall_at_1"] == result.recall_at_1


def test_cross_session_bad_input():
    with pytest.raises(DataError, match="at least 2 runs"):
        evaluate_runs(_runs(1))
    with pytest.raises(DataError, match="is empty"):
        Run("empty", np.zeros((0, 4)), np.zeros((0, 2)))
    with pytest.raises(DataError, match="3 descriptors for 2 positions"):
        Run("bad", np.zeros((3, 4)), np.zeros((2, 2)))
    far = _runs(2)
    far[1].positions = far[1].positions + 10_000.0
    with pytest.raises(DataError, match="no query of any run has a true neighbour"):
        evaluate_runs(far, radius=5.0)


def _write_pickles(tmp_path, runs, radius=10.0):
    database = [
        {i: {"query": f"{r.name}/{i}.bin", "northing": p[0], "easting": p[1]} for i, p in enumerate(r.positions)}
        for r in runs
    ]
    queries = []
    for n, run in enumerate(runs):
        entries = {}
        for i, p in enumerate(run.positions):
            entry = {"query": f"{run.name}/{i}.bin", "northing": p[0], "easting": p[1]}
            for m, other in enumerate(runs):
                if m != n:
                    entry[m] = np.flatnonzero(np.linalg.norm(other.positions - p, axis=1) <= radius).tolist()
            entries[i] = entry
        queries.append(entries)
    for name, data in (("db.pickle", database), ("q.pickle", queries)):
        with open(tmp_path / name, "wb") as handle:
            pickle.dump(data, handle)
    return tmp_path / "db.pickle", tmp_path / "q.pickle"


def test_pickle_protocol_equals_position_protocol(tmp_path):
    runs = _runs()
    sets = load_pnv_pickles(*_write_pickles(tmp_path, runs))
    np.testing.assert_allclose(pickle_positions(sets.database)[1], runs[1].positions)
    descriptors = [r.descriptors for r in runs]
    from_pickles = evaluate_pickles(sets, descriptors, descriptors)
    np.testing.assert_allclose(from_pickles.recall, evaluate_runs(runs, radius=10.0).recall)


def test_pickles_of_the_wrong_layout_raise(tmp_path):
    db, q = _write_pickles(tmp_path, _runs(2))
    bad = tmp_path / "bad.pickle"
    bad.write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(FileFormatError, match="bad.pickle.*one dict per run"):
        load_pnv_pickles(bad, q)
    bad.write_bytes(pickle.dumps([{0: {"query": "x.bin"}}]))
    with pytest.raises(FileFormatError, match="no northing/easting"):
        load_pnv_pickles(bad, q)
    bad.write_bytes(pickle.dumps([{0: {"file": "x.bin", "northing": 0, "easting": 0}}]))
    with pytest.raises(FileFormatError, match="no 'query' or 'query_velo' field"):
        load_pnv_pickles(bad, q)
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(FileFormatError, match="not a readable pickle"):
        load_pnv_pickles(bad, q)
    with pytest.raises(FileFormatError, match="positives outside database run"):
        load_pnv_pickles(db, _write_pickles_with_bad_positive(tmp_path, q))
    with pytest.raises(FileFormatError, match="does not exist"):
        load_pnv_pickles(tmp_path / "missing.pickle", q)


def _write_pickles_with_bad_positive(tmp_path, query_pickle):
    data = pickle.loads(query_pickle.read_bytes())
    data[0][0][1] = [10_000]
    path = tmp_path / "q_bad.pickle"
    path.write_bytes(pickle.dumps(data))
    return path


def test_kitti_split_uses_the_first_170_seconds_and_subsamples():
    stamps = np.arange(3000) * 0.1
    positions = np.column_stack([np.arange(3000) * 0.8, np.zeros(3000), np.zeros(3000)])
    database, queries = kitti_split(stamps, positions, KittiProtocol(min_displacement=7.0))
    assert stamps[database].max() < 170.0 <= stamps[queries].min()
    gaps = np.linalg.norm(np.diff(positions[np.r_[database, queries]], axis=0), axis=1)
    assert gaps.min() >= 7.0 - 1e-9 and gaps.max() < 7.0 + 0.8 + 1e-9
    np.testing.assert_array_equal(spatial_subsample(positions, 7.0), np.r_[database, queries])
    with pytest.raises(DataError, match="leaves"):
        kitti_split(stamps[:100], positions[:100])


def test_kitti_protocol_is_a_single_pair_against_the_map():
    rng = np.random.default_rng(2)
    positions = rng.uniform(0, 100, (80, 3))
    descriptors = positions + rng.normal(scale=3.0, size=positions.shape)
    result = evaluate_kitti(descriptors[:40], descriptors[40:], positions[:40], positions[40:], radius=10.0)
    truth = [np.flatnonzero(np.linalg.norm(positions[:40] - p, axis=1) <= 10.0) for p in positions[40:]]
    expected = recall_at_n(descriptors[:40], descriptors[40:], truth)
    np.testing.assert_allclose(result.recall, expected.recall)


def test_loop_protocol_best_candidate_respects_the_exclusion_window():
    count = 200
    t = np.linspace(0, 2 * np.pi, count)
    positions = np.column_stack([50 * np.cos(t), 50 * np.sin(t), np.zeros(count)])
    positions[150:] = positions[:50] + 0.5  # the end retraces the start
    stamps = np.arange(count) * 0.5
    rng = np.random.default_rng(4)
    descriptors = positions[:, :2] + rng.normal(scale=0.5, size=(count, 2))
    gt = loop_ground_truth(positions, stamps, LoopParams(exclusion_s=30.0))
    queries = best_candidates(descriptors, gt)
    for q, m, d in zip(queries.query, queries.match, queries.distance, strict=True):
        allowed = np.arange(gt.candidate_end[q])
        dist = np.linalg.norm(descriptors[allowed] - descriptors[q], axis=1)
        assert m == allowed[np.argmin(dist)] and d == pytest.approx(dist.min())
    result = evaluate_loops(descriptors, gt)
    assert result.recall_at_1 > 50 and 0 < result.curve.f1max <= 1
    with pytest.raises(DataError, match="descriptors for"):
        best_candidates(descriptors[:10], gt)
