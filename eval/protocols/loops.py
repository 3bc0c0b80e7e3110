"""Within-sequence loop-closure detection (LoGG3D-Net protocol) over one sequence's descriptors.

Every frame with candidates outside its exclusion window (`eval.groundtruth.LoopGroundTruth`) is a query;
its best candidate is the earlier frame with the smallest descriptor distance. The PR curve, F1max, AP and
Recall@1 then follow from `eval.metrics.loops`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eval.groundtruth import LoopGroundTruth
from eval.metrics.loops import LoopQueries, PRCurve, loop_detection_curve, recall_at_1
from eval.protocols.describe import pairwise_distances
from odometry.base.errors import DataError
from odometry.base.progress import progress_bar

#: Queries whose distance rows are computed at once (bounds memory at ~chunk x frames floats).
CHUNK = 256


@dataclass
class LoopEvaluation:
    queries: LoopQueries
    curve: PRCurve
    recall_at_1: float

    def as_dict(self) -> dict:
        return {
            **self.curve.as_dict(),
            "recall_at_1": self.recall_at_1,
            "queries": len(self.queries.query),
            "revisit_queries": int(self.queries.has_revisit.sum()),
        }


def best_candidates(descriptors: np.ndarray, gt: LoopGroundTruth, descriptor=None) -> LoopQueries:
    """Each query's nearest earlier candidate (outside the exclusion window) by descriptor distance."""
    descriptors = np.asarray(descriptors, dtype=np.float64)
    if len(descriptors) != len(gt.positions):
        raise DataError(f"{len(descriptors)} descriptors for {len(gt.positions)} ground-truth frames")
    queries = gt.queries
    match = np.zeros(len(queries), dtype=np.int64)
    distance = np.zeros(len(queries))
    with progress_bar(transient=True) as bar:
        task = bar.add_task("loop candidates", total=len(queries), unit="queries")
        for start in range(0, len(queries), CHUNK):
            chunk = queries[start : start + CHUNK]
            limit = int(gt.candidate_end[chunk].max())
            rows = pairwise_distances(descriptor, descriptors[chunk], descriptors[:limit])
            rows[np.arange(limit)[None, :] >= gt.candidate_end[chunk][:, None]] = np.inf
            match[start : start + len(chunk)] = np.argmin(rows, axis=1)
            distance[start : start + len(chunk)] = rows[np.arange(len(chunk)), match[start : start + len(chunk)]]
            bar.advance(task, len(chunk))
    match_distance = np.linalg.norm(gt.positions[queries] - gt.positions[match], axis=1)
    return LoopQueries(queries, match, distance, match_distance, gt.is_revisit[queries])


def evaluate_loops(descriptors: np.ndarray, gt: LoopGroundTruth, descriptor=None) -> LoopEvaluation:
    queries = best_candidates(descriptors, gt, descriptor)
    curve = loop_detection_curve(queries, gt.params.revisit_radius, gt.params.non_revisit_radius)
    return LoopEvaluation(queries, curve, recall_at_1(queries, gt.params.revisit_radius))


__all__ = ["LoopEvaluation", "best_candidates", "evaluate_loops"]
