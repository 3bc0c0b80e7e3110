"""Validation recall during training: cross-session retrieval on the held-out elements.

The PointNetVLAD protocol in small (spec D.2-D.3): every session is in turn the database and every other
session the queries; a query counts if it has a true neighbour (within ``radius``) in the database, and
Recall@1 / Recall@1% (`loopclosure.recall.recall_at_n`, the benchmark's own definition) are averaged over the
ordered (database, query) session pairs.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.spatial import cKDTree

from loopclosure.recall import recall_at_n


def cross_session_recall(
    embeddings: np.ndarray,
    positions: np.ndarray,
    sessions: np.ndarray,
    radius: float,
    groups: np.ndarray | None = None,
) -> dict[str, float]:
    """Mean Recall@1 and Recall@1% (percent) over ordered session pairs; NaN when no pair has a query.

    With ``groups`` (a label per element, one per session, e.g. its LiDAR model) only sessions of one group are
    paired.
    """
    r1, r1pct = [], []
    for db_ids, q_ids in _session_pairs(sessions, groups):
        truth = cKDTree(positions[db_ids]).query_ball_point(positions[q_ids], r=radius)
        result = recall_at_n(embeddings[db_ids], embeddings[q_ids], [np.asarray(t, dtype=np.int64) for t in truth])
        if result.evaluated:
            r1.append(result.recall_at_1)
            r1pct.append(result.one_percent)
    if not r1:
        return {"recall1": float("nan"), "recall1pct": float("nan")}
    return {"recall1": float(np.mean(r1)), "recall1pct": float(np.mean(r1pct))}


def true_match_distances(
    embeddings: np.ndarray,
    positions: np.ndarray,
    sessions: np.ndarray,
    radius: float,
    groups: np.ndarray | None = None,
) -> np.ndarray:
    """Descriptor distance from every query to its closest true neighbour (within ``radius``) in each other
    session (of the same group, with ``groups``): what a loop detector's threshold has to let through."""
    out = []
    for db_ids, q_ids in _session_pairs(sessions, groups):
        truths = cKDTree(positions[db_ids]).query_ball_point(positions[q_ids], r=radius)
        for i, truth in zip(q_ids, truths, strict=True):
            if truth:
                out.append(np.linalg.norm(embeddings[db_ids[truth]] - embeddings[i], axis=1).min())
    return np.asarray(out, dtype=np.float64)


def _session_pairs(sessions: np.ndarray, groups: np.ndarray | None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(database ids, query ids) of every ordered pair of different sessions (of one group, with ``groups``)."""
    for db in np.unique(sessions):
        db_ids = np.flatnonzero(sessions == db)
        for query in np.unique(sessions):
            q_ids = np.flatnonzero(sessions == query)
            if query != db and (groups is None or groups[q_ids[0]] == groups[db_ids[0]]):
                yield db_ids, q_ids
