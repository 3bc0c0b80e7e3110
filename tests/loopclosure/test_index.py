import numpy as np
import pytest

from loopclosure.index import DescriptorIndex, Exclusion
from odometry.base.errors import ConfigError, DataError


def brute_force(keys, ids, query, k, allowed, metric):
    """Reference: every allowed distance, sorted by (distance, id)."""
    if metric == "cosine":
        unit = keys / np.linalg.norm(keys, axis=1, keepdims=True)
        dist = 1.0 - unit @ (query / np.linalg.norm(query))
    else:
        dist = np.array([np.sqrt(np.sum((row - query) ** 2)) for row in keys])
    pairs = sorted((d, i) for d, i, a in zip(dist, ids, allowed, strict=True) if a)[:k]
    return np.array([i for _, i in pairs]), np.array([d for d, _ in pairs])


def filled(metric="l2", backend="exact", n=200, dim=16, seed=0):
    rng = np.random.default_rng(seed)
    keys = rng.normal(size=(n, dim))
    ids = rng.permutation(10 * n)[:n]
    index = DescriptorIndex(dim, metric, backend)
    for row, (key, id) in enumerate(zip(keys, ids, strict=True)):
        index.add(int(id), key, stamp=float(row), travelled=2.0 * row)
    return index, keys, ids


@pytest.mark.parametrize("metric", ["l2", "cosine"])
@pytest.mark.parametrize("backend", ["exact", "faiss"])
def test_top_k_matches_brute_force_with_exclusion(metric, backend):
    index, keys, ids = filled(metric, backend)
    rng = np.random.default_rng(1)
    stamps, travelled = np.arange(len(ids), dtype=float), 2.0 * np.arange(len(ids))
    for _ in range(5):
        query = rng.normal(size=keys.shape[1])
        now = 150.0
        exclusion = Exclusion(stamp=now, travelled=2 * now, window_s=30.0, window_m=100.0)
        got_ids, got_dist = index.search(query, 7, exclusion)
        allowed = ((now - stamps) >= 30.0) & ((2 * now - travelled) >= 100.0)
        want_ids, want_dist = brute_force(keys, ids, query, 7, allowed, metric)
        np.testing.assert_array_equal(got_ids, want_ids)
        np.testing.assert_allclose(got_dist, want_dist, rtol=1e-5, atol=1e-5)
        assert not np.isin(got_ids, ids[~allowed]).any()


def test_distance_window_alone_and_predicate():
    index, keys, ids = filled()
    query = keys[10]
    # the travelled window excludes the last 50 m (25 entries) even without stamps
    got, _ = index.search(query, 500, Exclusion(travelled=2.0 * 199, window_m=50.0))
    assert len(got) == 200 - 25
    assert not np.isin(ids[-25:], got).any()
    got, _ = index.search(query, 3, Exclusion(predicate=lambda candidate_ids: candidate_ids == ids[10]))
    assert ids[10] not in got
    assert len(got) == 3


def test_ties_broken_by_id_and_exact_is_deterministic():
    index = DescriptorIndex(2)
    for id in (9, 3, 7, 1):
        index.add(id, np.array([1.0, 0.0]))
    got, dist = index.search(np.zeros(2), 4)
    np.testing.assert_array_equal(got, [1, 3, 7, 9])
    np.testing.assert_allclose(dist, 1.0)


def test_remove_and_growth():
    index, keys, ids = filled(n=40)
    index.remove(int(ids[5]))
    assert len(index) == 39
    got, dist = index.search(keys[5], 1)
    assert got[0] != ids[5]
    # removing keeps the other entries and their stamps
    allowed = np.ones(40, dtype=bool)
    allowed[5] = False
    want, _ = brute_force(keys, ids, keys[5], 10, allowed, "l2")
    np.testing.assert_array_equal(index.search(keys[5], 10)[0], want)


def test_bad_input():
    index = DescriptorIndex(4)
    with pytest.raises(DataError, match="4"):
        index.add(0, np.zeros(3))
    with pytest.raises(DataError, match="NaN"):
        index.add(0, np.array([0.0, np.nan, 0.0, 0.0]))
    index.add(0, np.zeros(4))
    with pytest.raises(DataError, match="already"):
        index.add(0, np.ones(4))
    with pytest.raises(ConfigError):
        DescriptorIndex(4, metric="manhattan")
    assert len(DescriptorIndex(4).search(np.zeros(4), 3)[0]) == 0
