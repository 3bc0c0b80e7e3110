"""Loop-closure detection metrics: PR curve over the descriptor-distance threshold, F1max, AP, Recall@1.

Two framings:

- `binary_pr_curve`: generic scores and binary labels (identical to scikit-learn's
  ``precision_recall_curve`` / ``average_precision_score``).
- `loop_detection_curve`: the LoGG3D-Net within-sequence protocol. Each query keeps its best candidate
  (smallest descriptor distance among the frames outside the exclusion window); at threshold tau a query
  with distance <= tau is a detection: a true positive when the candidate lies within the revisit radius,
  a false positive when it lies beyond the non-revisit radius (in between: neither). An undetected query
  is a false negative when a true revisit existed for it.

`loop_precision_recall` scores the closures a SLAM run accepted after geometric verification.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odometry.base.errors import DataError


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall at each threshold, ascending, with the summary numbers.

    ``thresholds[i]`` accepts every score >= it (binary framing) or every distance <= it (loop framing).
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray

    @property
    def f1(self) -> np.ndarray:
        denom = self.precision + self.recall
        return np.divide(2 * self.precision * self.recall, denom, out=np.zeros_like(denom), where=denom > 0)

    @property
    def f1max(self) -> float:
        return float(self.f1.max()) if len(self.f1) else 0.0

    @property
    def f1max_threshold(self) -> float:
        return float(self.thresholds[int(np.argmax(self.f1))]) if len(self.f1) else float("nan")

    @property
    def average_precision(self) -> float:
        """``sum_k (R_k - R_{k-1}) P_k`` over thresholds of rising recall (scikit-learn's definition)."""
        # Within equal recall (equal TP) the strictest threshold has the fewest false positives, so ties are
        # broken by falling precision: the step into a recall level then takes that point's precision.
        order = np.lexsort((-self.precision, self.recall))
        recall, precision = self.recall[order], self.precision[order]
        return float(np.sum(np.diff(np.concatenate([[0.0], recall])) * precision))

    def as_dict(self) -> dict:
        return {"f1max": self.f1max, "f1max_threshold": self.f1max_threshold, "ap": self.average_precision}


def _counts_to_curve(thresholds: np.ndarray, tp: np.ndarray, fp: np.ndarray, fn: np.ndarray) -> PRCurve:
    detected = tp + fp
    precision = np.divide(tp, detected, out=np.ones_like(tp, dtype=np.float64), where=detected > 0)
    relevant = tp + fn
    recall = np.divide(tp, relevant, out=np.zeros_like(tp, dtype=np.float64), where=relevant > 0)
    return PRCurve(np.asarray(thresholds, dtype=np.float64), precision, recall)


def binary_pr_curve(scores: np.ndarray, labels: np.ndarray) -> PRCurve:
    """PR curve of binary ``labels`` ranked by ``scores`` (higher = more likely a loop), one point per score."""
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels, dtype=bool)
    if scores.shape != labels.shape or scores.ndim != 1:
        raise DataError(f"scores {scores.shape} and labels {labels.shape} must be equal-length vectors")
    if len(scores) == 0 or not labels.any():
        raise DataError("a PR curve needs at least one positive label")
    order = np.argsort(-scores, kind="stable")
    scores, labels = scores[order], labels[order]
    # The last index of each run of equal scores: everything up to it is accepted at that threshold.
    ends = np.r_[np.flatnonzero(np.diff(scores)), len(scores) - 1]
    tp = np.cumsum(labels)[ends]
    fp = (ends + 1) - tp
    fn = labels.sum() - tp
    curve = _counts_to_curve(scores[ends], tp, fp, fn)
    return PRCurve(curve.thresholds[::-1], curve.precision[::-1], curve.recall[::-1])


@dataclass(frozen=True)
class LoopQueries:
    """Per query of a within-sequence evaluation: its best candidate and what the ground truth says.

    Attributes:
        query: (Q,) frame index of each query.
        match: (Q,) frame index of its best candidate.
        distance: (Q,) descriptor distance to that candidate.
        match_distance: (Q,) metres between the query and the candidate (ground truth).
        has_revisit: (Q,) whether any candidate lies within the revisit radius.
    """

    query: np.ndarray
    match: np.ndarray
    distance: np.ndarray
    match_distance: np.ndarray
    has_revisit: np.ndarray


def loop_detection_curve(
    queries: LoopQueries, revisit_radius: float = 3.0, non_revisit_radius: float = 20.0
) -> PRCurve:
    """LoGG3D-Net-style PR curve, one point per distinct best-candidate distance."""
    if len(queries.distance) == 0:
        raise DataError("no query has a candidate outside the exclusion window: nothing to evaluate")
    if not queries.has_revisit.any():
        raise DataError("no query revisits a place within the revisit radius: recall is undefined")
    order = np.argsort(queries.distance, kind="stable")
    distance = queries.distance[order]
    correct = queries.match_distance[order] <= revisit_radius
    wrong = queries.match_distance[order] > non_revisit_radius
    revisit = queries.has_revisit[order]
    ends = np.r_[np.flatnonzero(np.diff(distance)), len(distance) - 1]
    tp = np.cumsum(correct)[ends]
    fp = np.cumsum(wrong)[ends]
    fn = revisit.sum() - np.cumsum(revisit)[ends]
    return _counts_to_curve(distance[ends], tp, fp, fn)


def recall_at_1(queries: LoopQueries, revisit_radius: float = 3.0) -> float:
    """Share (%) of the queries that have a revisit whose best candidate lies within the revisit radius."""
    revisit = queries.has_revisit
    if not revisit.any():
        return float("nan")
    return float(np.mean(queries.match_distance[revisit] <= revisit_radius) * 100.0)


def loop_precision_recall(
    accepted: np.ndarray,
    positions: np.ndarray,
    revisit_frames: np.ndarray,
    radius: float = 3.0,
) -> dict:
    """Precision and recall of the loop closures a SLAM run accepted.

    Args:
        accepted: (K, 2) frame indices ``(query_frame, match_frame)`` of the accepted closures.
        positions: (M, 3) ground-truth positions by frame.
        revisit_frames: frame indices that truly revisit a place (ground truth `is_revisit`); recall is the
            share of them that got a correct accepted closure.
        radius: a closure is correct when its two frames are at most this far apart.
    """
    accepted = np.asarray(accepted, dtype=np.int64).reshape(-1, 2)
    positions = np.asarray(positions, dtype=np.float64)
    if len(accepted) and (accepted.min() < 0 or accepted.max() >= len(positions)):
        raise DataError(f"closure frame indices outside the {len(positions)} ground-truth poses")
    gaps = np.linalg.norm(positions[accepted[:, 0]] - positions[accepted[:, 1]], axis=1)
    correct = gaps <= radius
    revisit_frames = np.unique(np.asarray(revisit_frames, dtype=np.int64))
    found = np.isin(revisit_frames, accepted[correct, 0])
    return {
        "accepted": len(accepted),
        "true_positives": int(correct.sum()),
        "false_positives": int((~correct).sum()),
        "precision": float(correct.mean()) if len(accepted) else float("nan"),
        "recall": float(found.mean()) if len(revisit_frames) else float("nan"),
        "revisits": len(revisit_frames),
        "max_error_m": float(gaps.max()) if len(gaps) else 0.0,
    }


__all__ = [
    "LoopQueries",
    "PRCurve",
    "binary_pr_curve",
    "loop_detection_curve",
    "loop_precision_recall",
    "recall_at_1",
]
