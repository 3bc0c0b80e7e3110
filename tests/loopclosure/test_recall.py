"""Recall@N / Recall@1% against a brute-force statement of the PointNetVLAD evaluation loop."""

import numpy as np
import pytest

from loopclosure.recall import one_percent_threshold, recall_at_n
from odometry.base.errors import DataError


def _brute_recall(database, queries, truth, n_max=25):
    """The PointNetVLAD loop, written with a full distance matrix instead of a tree."""
    threshold = max(int(round(len(database) / 100)), 1)
    dist = np.linalg.norm(queries[:, None] - database[None], axis=2)
    per_rank, one_percent, evaluated = np.zeros(n_max), 0, 0
    for i, true in enumerate(truth):
        if len(true) == 0:
            continue
        evaluated += 1
        ranked = np.argsort(dist[i])[:n_max]
        for j, index in enumerate(ranked):
            if index in true:
                per_rank[j] += 1
                break
        if set(ranked[:threshold]) & set(true):
            one_percent += 1
    return np.cumsum(per_rank) / evaluated * 100, one_percent / evaluated * 100, threshold


@pytest.mark.parametrize(("size", "threshold"), [(250, 2), (350, 4), (50, 1), (450, 4), (149, 1), (151, 2)])
def test_one_percent_threshold_rounds_half_to_even(size, threshold):
    assert one_percent_threshold(size) == threshold


@pytest.mark.parametrize("size", [250, 350, 50])
def test_recall_equals_brute_force(size):
    rng = np.random.default_rng(size)
    database = rng.normal(size=(size, 8))
    source = rng.integers(0, size, 120)
    queries = database[source] + rng.normal(scale=0.5, size=(120, 8))
    # Places on a line: database entries within 2 places of the query's own place are true neighbours.
    truth = [np.flatnonzero(np.abs(np.arange(size) - s) <= 2) for s in source]
    truth[0] = np.zeros(0, dtype=int)  # one query without a true neighbour: not evaluated
    result = recall_at_n(database, queries, truth)
    expected, one_percent, threshold = _brute_recall(database, queries, truth)
    assert result.threshold == threshold
    assert result.evaluated == 119
    np.testing.assert_allclose(result.recall, expected, atol=1e-9)
    assert result.one_percent == pytest.approx(one_percent)
    assert 0 < result.recall_at_1 < 100  # the noise makes the problem neither trivial nor hopeless


def test_recall_small_database_and_bad_input():
    rng = np.random.default_rng(1)
    database = rng.normal(size=(10, 4))
    result = recall_at_n(database, database.copy(), [np.array([i]) for i in range(10)])
    assert result.recall[0] == 100.0 and result.recall[-1] == 100.0 and len(result.recall) == 25
    with pytest.raises(DataError, match="database is empty"):
        recall_at_n(np.zeros((0, 4)), database, [np.array([0])] * 10)
    with pytest.raises(DataError, match="query set is empty"):
        recall_at_n(database, np.zeros((0, 4)), [])
    with pytest.raises(DataError, match="4 values, queries 3"):
        recall_at_n(database, database[:, :3], [np.array([0])] * 10)
