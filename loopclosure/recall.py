"""Retrieval recall as the PointNetVLAD evaluation computes it: Recall@N (N = 1..25) and Recall@1%.

For one (database, query set) pair: a k-d tree over the database descriptors answers each query with its
k = 25 nearest neighbours (Euclidean); only queries with at least one true neighbour in the database are
evaluated. Recall@N counts a query at rank j when its first true neighbour is the j-th result (cumulative);
Recall@1% counts a query when any of its top ``max(int(round(|DB| / 100)), 1)`` results is a true
neighbour, with Python's ``round`` (half to even: 350 -> 4, 250 -> 2, 50 -> 1), among the 25 retrieved.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from odometry.base.errors import DataError

#: Neighbours retrieved per query by the PointNetVLAD protocol.
NUM_NEIGHBOURS = 25

#: ``(database (D, d), queries (Q, d), k) -> (Q, k)`` indices of the nearest database entries, best first.
Ranker = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


@dataclass(frozen=True)
class RecallResult:
    """Recall of one database/query pair, in percent.

    Attributes:
        recall: (n_max,) Recall@1..n_max.
        one_percent: Recall@1%.
        threshold: the number of results Recall@1% looks at.
        evaluated: queries with at least one true neighbour (the denominator).
        queries: all queries.
    """

    recall: np.ndarray
    one_percent: float
    threshold: int
    evaluated: int
    queries: int

    @property
    def recall_at_1(self) -> float:
        return float(self.recall[0])


def one_percent_threshold(database_size: int) -> int:
    """``max(int(round(|DB| / 100)), 1)`` with Python's half-to-even ``round``, as in the reference code."""
    return max(int(round(database_size / 100.0)), 1)


def euclidean_ranker(database: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """k nearest database descriptors of every query by a k-d tree (what ``sklearn.neighbors.KDTree`` returns)."""
    _, indices = cKDTree(database).query(queries, k=k)
    return np.asarray(indices, dtype=np.int64).reshape(len(queries), k)


def _check_descriptors(values: np.ndarray, name: str) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise DataError(f"{name} descriptors must be a (N, dim) array, got shape {values.shape}")
    if len(values) == 0:
        raise DataError(f"the {name} is empty: no descriptor to evaluate")
    if not np.all(np.isfinite(values)):
        raise DataError(f"{name} descriptors hold NaN or infinite values")
    return values


def recall_at_n(
    database: np.ndarray,
    queries: np.ndarray,
    true_neighbours: Sequence[np.ndarray],
    n_max: int = NUM_NEIGHBOURS,
    ranker: Ranker = euclidean_ranker,
) -> RecallResult:
    """Recall@1..n_max and Recall@1% of ``queries`` against ``database``.

    ``true_neighbours[i]`` holds the database indices that count as correct for query i (empty: the query is
    not evaluated). With fewer than ``n_max`` database entries every entry is retrieved and Recall@N stays
    flat beyond |DB| (the reference code would fail there).
    """
    database = _check_descriptors(database, "database")
    queries = _check_descriptors(queries, "query set")
    if database.shape[1] != queries.shape[1]:
        raise DataError(f"database descriptors have {database.shape[1]} values, queries {queries.shape[1]}")
    if len(true_neighbours) != len(queries):
        raise DataError(f"{len(true_neighbours)} true-neighbour lists for {len(queries)} queries")
    threshold = one_percent_threshold(len(database))
    # Like the reference, only n_max results are retrieved, so Recall@1% looks at min(threshold, n_max) of
    # them: this matters only for databases above 2549 entries.
    k = min(n_max, len(database))
    ranked = ranker(database, queries, k)
    first_hit = np.full(len(queries), -1)
    evaluated = np.array([len(t) > 0 for t in true_neighbours])
    for i in np.flatnonzero(evaluated):
        hits = np.flatnonzero(np.isin(ranked[i], true_neighbours[i]))
        if len(hits):
            first_hit[i] = hits[0]
    count = int(evaluated.sum())
    if count == 0:
        return RecallResult(np.full(n_max, np.nan), float("nan"), threshold, 0, len(queries))
    per_rank = np.bincount(first_hit[first_hit >= 0], minlength=k)[:n_max]
    recall = np.zeros(n_max)
    recall[: len(per_rank)] = np.cumsum(per_rank) / count * 100.0
    if len(per_rank) < n_max:
        recall[len(per_rank) :] = recall[len(per_rank) - 1]
    hit_one_percent = (first_hit >= 0) & (first_hit < threshold)
    return RecallResult(recall, float(hit_one_percent.sum() / count * 100.0), threshold, count, len(queries))


__all__ = ["NUM_NEIGHBOURS", "RecallResult", "euclidean_ranker", "one_percent_threshold", "recall_at_n"]
