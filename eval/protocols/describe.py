"""Descriptors of whole sequences, and the ranker that searches them the way each descriptor is meant to be searched."""

from __future__ import annotations

from collections.abc import Sequence as Seq

import numpy as np

from loopclosure.descriptor import Descriptor
from odometry.base.progress import progress_bar
from odometry.frame import Sequence

#: Ring-key candidates Scan Context re-ranks with its column-shift distance (the Scan Context paper's 10).
SCANCONTEXT_CANDIDATES = 10


def describe_sequence(
    sequence: Sequence, descriptor: Descriptor, indices: Seq[int] | None = None, show_progress: bool = True
) -> np.ndarray:
    """(len(indices), dim) descriptors of the chosen frames (all by default), with a progress bar."""
    indices = range(len(sequence)) if indices is None else indices
    out = np.zeros((len(indices), descriptor.dim), dtype=np.float32)
    with progress_bar(transient=not show_progress) as bar:
        task = bar.add_task(f"describing {sequence.name}", total=len(indices), unit="scans")
        for row, index in enumerate(indices):
            frame = sequence[int(index)]
            out[row] = descriptor.describe(frame.points, frame.intensity, sequence.sensor)
            bar.advance(task)
    return out


def descriptor_ranker(descriptor: Descriptor | None):
    """A `loopclosure.recall.Ranker` for ``descriptor``.

    Learned descriptors (and None): Euclidean k-d tree on the descriptors. Descriptors whose retrieval key
    differs from the descriptor (Scan Context): k-d tree on the keys for candidates, re-ranked by
    ``descriptor.distance``, as a loop detector would use them.
    """
    from loopclosure.recall import euclidean_ranker

    if descriptor is None or descriptor.key_dim == descriptor.dim:
        return euclidean_ranker

    def rerank(database: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
        pool = min(len(database), max(k, SCANCONTEXT_CANDIDATES))
        keys_db = descriptor.retrieval_key(database.astype(np.float32))
        keys_q = descriptor.retrieval_key(queries.astype(np.float32))
        candidates = euclidean_ranker(keys_db, keys_q, pool)
        ranked = np.zeros((len(queries), k), dtype=np.int64)
        for i, row in enumerate(candidates):
            distances = [descriptor.distance(queries[i], database[j])[0] for j in row]
            ranked[i] = row[np.argsort(distances, kind="stable")][:k]
        return ranked

    return rerank


def pairwise_distances(descriptor: Descriptor | None, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q, D) descriptor distances: Euclidean (vectorised) or the descriptor's own distance."""
    if descriptor is None or descriptor.key_dim == descriptor.dim:
        queries, database = np.asarray(queries, np.float64), np.asarray(database, np.float64)
        sq = (queries**2).sum(1)[:, None] + (database**2).sum(1)[None] - 2.0 * queries @ database.T
        return np.sqrt(np.maximum(sq, 0.0))
    return np.array([[descriptor.distance(q, d)[0] for d in database] for q in queries])
