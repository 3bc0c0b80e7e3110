"""KITTI generalisation (MinkLoc3D-SI / EgoNN protocol): the first 170 s of sequence 00 as database, the rest
as queries.

Both parts are spatially sub-sampled (a scan is kept once it lies ``min_displacement`` metres from the last
kept one). The default 7 m gives 163 database and 336 query scans on sequence 00 (the authors' pickles hold
159 and 302). A single (database, queries) pair is evaluated, with no m != n exclusion (spec D.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eval.groundtruth import neighbours_within
from loopclosure.recall import Ranker, RecallResult, euclidean_ranker, recall_at_n
from odometry.base.errors import DataError


@dataclass(frozen=True)
class KittiProtocol:
    """Attributes: map_seconds (database time span), min_displacement (m between kept scans), radius (m)."""

    map_seconds: float = 170.0
    min_displacement: float = 7.0
    radius: float = 10.0


def spatial_subsample(positions: np.ndarray, min_displacement: float) -> np.ndarray:
    """Indices of the scans kept by walking the sequence and keeping one every ``min_displacement`` metres."""
    kept = [0]
    for index in range(1, len(positions)):
        if np.linalg.norm(positions[index] - positions[kept[-1]]) >= min_displacement:
            kept.append(index)
    return np.asarray(kept, dtype=np.int64)


def kitti_split(
    stamps: np.ndarray, positions: np.ndarray, protocol: KittiProtocol | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(database frame indices, query frame indices) of one sequence."""
    protocol = protocol or KittiProtocol()
    stamps = np.asarray(stamps, dtype=np.float64)
    if len(stamps) != len(positions):
        raise DataError(f"{len(stamps)} stamps for {len(positions)} positions")
    if len(stamps) == 0:
        raise DataError("the sequence is empty")
    kept = spatial_subsample(np.asarray(positions, dtype=np.float64), protocol.min_displacement)
    in_map = stamps[kept] - stamps[0] < protocol.map_seconds
    database, queries = kept[in_map], kept[~in_map]
    if len(database) == 0 or len(queries) == 0:
        raise DataError(
            f"the sequence spans {stamps[-1] - stamps[0]:.1f} s: a {protocol.map_seconds} s database leaves "
            f"{len(database)} database and {len(queries)} query scans"
        )
    return database, queries


def evaluate_kitti(
    database_descriptors: np.ndarray,
    query_descriptors: np.ndarray,
    database_positions: np.ndarray,
    query_positions: np.ndarray,
    radius: float = KittiProtocol.radius,
    ranker: Ranker = euclidean_ranker,
) -> RecallResult:
    """Recall of the queries against the database, true neighbours within ``radius`` metres."""
    truth = neighbours_within(database_positions, query_positions, radius)
    return recall_at_n(database_descriptors, query_descriptors, truth, ranker=ranker)


__all__ = ["KittiProtocol", "evaluate_kitti", "kitti_split", "spatial_subsample"]
