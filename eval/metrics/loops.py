"""Loop-closure detection metrics: PR curve over the descriptor-distance threshold, F1max, AP, Recall@1.

Two framings:

- `binary_pr_curve`: generic scores and binary labels (identical to scikit-learn's
  ``precision_recall_curve`` / ``average_precision_score``).
- `loop_detection_curve`: the LoGG3D-Net within-sequence protocol. Each query keeps its best candidate
  (smallest descriptor distance among the frames outside the exclusion window); at threshold tau a query
  with distance <= tau is a detection: a true positive when the candidate lies within the revisit radius,
  a false positive when it lies beyond the non-revisit radius (in between: neither). An undetected query
  is a false negative when a true revisit existed for it.

`score_closures` scores the loops a SLAM run accepted after geometric verification: true or false by their
relative pose (`odometry.base.loop_truth`, the one definition), and the revisits they left unclosed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eval.groundtruth import LoopParams, loop_ground_truth
from odometry.base.errors import DataError
from odometry.base.geometry import cumulative_distance
from odometry.base.loop_truth import TRUE_LOOP_ROTATION_DEG, TRUE_LOOP_TRANSLATION_M, loop_truth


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


def distance_pr_curve(distances: np.ndarray, labels: np.ndarray) -> PRCurve:
    """PR curve of binary ``labels`` ranked by a distance (smaller = more likely a loop), e.g. the descriptor
    distance of verified candidates; ``thresholds`` are distances, ascending, each accepting every distance <= it."""
    curve = binary_pr_curve(-np.asarray(distances, dtype=np.float64), labels)
    return PRCurve(-curve.thresholds[::-1], curve.precision[::-1], curve.recall[::-1])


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


@dataclass(frozen=True)
class RevisitParams:
    """Which revisits a SLAM run should have closed (the revisit radius decides only this, never whether a
    loop is true: that is `odometry.base.loop_truth`).

    A frame revisits a place when an earlier frame, more than ``exclude_recent_m`` of travel before it (the
    loop detector's own window), lies within ``radius_m`` by the ground truth; 5 m takes in the opposite lane,
    which ICP verification registers. Consecutive revisiting frames make one stretch, cut into windows of at
    most ``window_m`` of travel: a revisit is one window, and it is missed when no true accepted loop has its
    query frame in it. 20 m: with a loop that often, the odometry's drift between loops (0.1-1 % of the
    distance) stays at centimetres to decimetres.
    """

    radius_m: float = 5.0
    exclude_recent_m: float = 30.0
    window_m: float = 20.0


def revisit_windows(gt_poses: np.ndarray, params: RevisitParams | None = None) -> np.ndarray:
    """(W, 2) first and last frame of each revisit window of a route (`RevisitParams`), in frame order."""
    params = params or RevisitParams()
    gt_poses = np.asarray(gt_poses, dtype=np.float64)
    if len(gt_poses) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    loop_params = LoopParams(revisit_radius=params.radius_m, exclusion_m=params.exclude_recent_m)
    revisit = loop_ground_truth(gt_poses[:, :3, 3], np.arange(len(gt_poses), dtype=float), loop_params).is_revisit
    travelled = cumulative_distance(gt_poses)
    windows, start = [], None
    for frame in range(len(gt_poses) + 1):
        inside = frame < len(gt_poses) and revisit[frame]
        if start is not None and (not inside or travelled[frame] - travelled[start] > params.window_m):
            windows.append((start, frame - 1))
            start = None
        if inside and start is None:
            start = frame
    return np.asarray(windows, dtype=np.int64).reshape(-1, 2)


def closed_windows(windows: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """(W,) whether each revisit window ``[first, last]`` meets one of the (K, 2) frame ``spans`` of true loops
    (a loop's query keyframe: one frame; a baseline's query local map: its frames)."""
    windows = np.asarray(windows, dtype=np.int64).reshape(-1, 2)
    spans = np.asarray(spans, dtype=np.int64).reshape(-1, 2)
    if len(spans) == 0:
        return np.zeros(len(windows), dtype=bool)
    return np.any((spans[None, :, 0] <= windows[:, None, 1]) & (spans[None, :, 1] >= windows[:, None, 0]), axis=1)


def score_closures(
    gt_poses: np.ndarray,
    query_frames: np.ndarray,
    match_frames: np.ndarray,
    relative_poses: np.ndarray,
    params: RevisitParams | None = None,
    translation_m: float = TRUE_LOOP_TRANSLATION_M,
    rotation_deg: float = TRUE_LOOP_ROTATION_DEG,
) -> dict:
    """The accepted loops of a SLAM run against the ground truth: true and false (`odometry.base.loop_truth`),
    precision, and the revisits (`revisit_windows`) that got no true loop.

    Args:
        gt_poses: (M, 4, 4) ground truth of every frame, in the run's sensor frame (``gt_poses_kitti.txt``).
        query_frames, match_frames: (K,) frames of each accepted loop.
        relative_poses: (K, 4, 4) ``T_match_query`` of each.
    """
    params = params or RevisitParams()
    truth = loop_truth(gt_poses, query_frames, match_frames, relative_poses, translation_m, rotation_deg)
    windows = revisit_windows(gt_poses, params)
    closed_queries = np.asarray(query_frames, dtype=np.int64).reshape(-1)[truth.true]
    closed = closed_windows(windows, np.column_stack([closed_queries, closed_queries]))
    return {
        "accepted": len(truth),
        "true": int(truth.true.sum()),
        "false": truth.false_count,
        "precision": float(truth.true.mean()) if len(truth) else float("nan"),
        "revisits": len(windows),
        "missed_revisits": int(np.count_nonzero(~closed)),
        "revisits_closed_pct": float(100.0 * closed.mean()) if len(windows) else float("nan"),
        "max_translation_error_m": float(truth.translation_error_m.max()) if len(truth) else 0.0,
        "max_rotation_error_deg": float(truth.rotation_error_deg.max()) if len(truth) else 0.0,
        "truth": truth.thresholds(),
        "revisit": {"radius_m": params.radius_m, "window_m": params.window_m},
    }


__all__ = [
    "LoopQueries",
    "PRCurve",
    "binary_pr_curve",
    "closed_windows",
    "distance_pr_curve",
    "loop_detection_curve",
    "RevisitParams",
    "revisit_windows",
    "score_closures",
    "recall_at_1",
]
