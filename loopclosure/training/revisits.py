"""Revisits from poses: true neighbours, the condition of each revisit, recall per query and its uncertainty.

The held-out benchmark (`eval.bench.recall`) and validation during training share these pure functions of
poses, session labels and descriptors (training may not import ``eval``).

A query q is searched in one database (the scans of one drive). Its true neighbours T(q) are the database
scans within ``radius`` metres. For each pair (q, d in T(q)):

- heading difference: the angle between the two driving directions, in [0, 180] degrees;
- lateral offset: the distance of q from the line d drove along, ``|(p_q - p_d) . left(yaw_d)|``;
- session: whether q and d come from the same session (season, parked cars) or another one.

The query's condition holds only when every pair agrees (`ConditionRules` has the thresholds):

============  ==================  ======================  =============
condition     heading difference  lateral offset          session
============  ==================  ======================  =============
same_dir      < 45 deg            < 3 m                   same
opposite_dir  > 135 deg           any (within radius)     same
lateral       < 45 deg            3 - 8 m                 same
season        < 45 deg            < 3 m                   another
============  ==================  ======================  =============

A query whose pairs disagree (a junction, a street the database drove both ways) has no condition (""),
nor has a query without true neighbour. ``cross_sensor`` is a same_dir query whose database was recorded
with another LiDAR: sensors are not poses, so the caller assigns it.

Recall@1 counts a query when the first answer is a true neighbour; Recall@1% when any of the first
``loopclosure.recall.one_percent_threshold(|DB|)`` answers is. Uncertainty: the Wilson score interval of a
binomial proportion over the queries (`wilson_interval`). Queries close to each other are correlated, so it
is a lower bound on the real spread between worlds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from loopclosure.recall import Ranker
from odometry.base.errors import DataError

SAME_DIR, OPPOSITE_DIR, LATERAL, SEASON, CROSS_SENSOR = "same_dir", "opposite_dir", "lateral", "season", "cross_sensor"
#: Every condition, in the order reports list them.
CONDITIONS = (SAME_DIR, OPPOSITE_DIR, LATERAL, SEASON, CROSS_SENSOR)


@dataclass(frozen=True)
class ConditionRules:
    """Thresholds of the revisit conditions (module docstring)."""

    same_heading_deg: float = 45.0
    opposite_heading_deg: float = 135.0
    in_lane_m: float = 3.0
    lateral_m: tuple[float, float] = (3.0, 8.0)


@dataclass(frozen=True)
class Places:
    """Where and how scans were taken: (M, 2) positions (m), (M,) headings (rad), (M,) session ids."""

    xy: np.ndarray
    yaw: np.ndarray
    session: np.ndarray

    def __post_init__(self) -> None:
        if self.xy.ndim != 2 or self.xy.shape[1] != 2 or not len(self.xy) == len(self.yaw) == len(self.session):
            raise DataError(
                f"places need (M, 2) positions with M headings and sessions, got {self.xy.shape}, "
                f"{np.shape(self.yaw)}, {np.shape(self.session)}"
            )
        if not (np.all(np.isfinite(self.xy)) and np.all(np.isfinite(self.yaw))):
            raise DataError("places hold NaN or infinite positions or headings")

    @classmethod
    def from_poses(cls, poses: np.ndarray, session: int | np.ndarray) -> Places:
        """Planar position and heading (the x axis) of (M, 4, 4) poses."""
        poses = np.asarray(poses, dtype=np.float64)
        session = np.broadcast_to(np.asarray(session, dtype=np.int64), (len(poses),)).copy()
        return cls(poses[:, :2, 3].copy(), np.arctan2(poses[:, 1, 0], poses[:, 0, 0]), session)

    def __len__(self) -> int:
        return len(self.xy)

    def subset(self, indices: np.ndarray) -> Places:
        indices = np.asarray(indices, dtype=np.int64)
        return Places(self.xy[indices], self.yaw[indices], self.session[indices])


def true_neighbours(queries: Places, database: Places, radius: float) -> list[np.ndarray]:
    """For each query, the sorted indices of the database scans within ``radius`` metres."""
    if len(database) == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(len(queries))]
    found = cKDTree(database.xy).query_ball_point(queries.xy, r=radius) if len(queries) else []
    return [np.asarray(sorted(f), dtype=np.int64) for f in found]


def pair_geometry(queries: Places, q: int, database: Places, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heading difference (deg, [0, 180]) and lateral offset (m) of query ``q`` from database scans ``d``."""
    turn = np.abs((queries.yaw[q] - database.yaw[d] + np.pi) % (2.0 * np.pi) - np.pi)
    left = np.column_stack([-np.sin(database.yaw[d]), np.cos(database.yaw[d])])
    lateral = np.abs(np.einsum("ij,ij->i", queries.xy[q] - database.xy[d], left))
    return np.degrees(turn), lateral


def query_conditions(
    queries: Places, database: Places, radius: float, rules: ConditionRules = ConditionRules()
) -> np.ndarray:
    """(Q,) condition of every query against ``database`` ("" where none holds; see the module docstring)."""
    out = np.full(len(queries), "", dtype=object)
    for q, neighbours in enumerate(true_neighbours(queries, database, radius)):
        if len(neighbours) == 0:
            continue
        turn, lateral = pair_geometry(queries, q, database, neighbours)
        sessions = database.session[neighbours]
        same_session, other_session = np.all(sessions == queries.session[q]), np.all(sessions != queries.session[q])
        aligned = np.all(turn < rules.same_heading_deg)
        in_lane = np.all(lateral < rules.in_lane_m)
        if aligned and in_lane and same_session:
            out[q] = SAME_DIR
        elif aligned and in_lane and other_session:
            out[q] = SEASON
        elif np.all(turn > rules.opposite_heading_deg) and same_session:
            out[q] = OPPOSITE_DIR
        elif aligned and np.all((lateral >= rules.lateral_m[0]) & (lateral <= rules.lateral_m[1])) and same_session:
            out[q] = LATERAL
    return out


def spread_along(xy: np.ndarray, candidates: np.ndarray, count: int, min_spacing: float) -> np.ndarray:
    """Up to ``count`` of the ``candidates`` (indices into the drive ``xy``, in driving order), evenly spread
    over the distance driven and at least ``min_spacing`` metres apart (the first one always kept)."""
    candidates = np.asarray(candidates, dtype=np.int64)
    if len(candidates) == 0 or count <= 0:
        return np.zeros(0, dtype=np.int64)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])[candidates]
    kept = [0]
    for i in range(1, len(candidates)):
        if travelled[i] - travelled[kept[-1]] >= min_spacing:
            kept.append(i)
    kept = np.asarray(kept)
    if len(kept) > count:
        kept = kept[np.round(np.linspace(0, len(kept) - 1, count)).astype(np.int64)]
    return candidates[kept]


def first_hit_ranks(
    database: np.ndarray, queries: np.ndarray, neighbours: list[np.ndarray], ranker: Ranker, k: int
) -> np.ndarray:
    """(Q,) rank (0 = first answer) of the first true neighbour among the ``k`` best answers, -1 if none."""
    if len(queries) != len(neighbours):
        raise DataError(f"{len(neighbours)} true-neighbour lists for {len(queries)} queries")
    if len(queries) == 0:
        return np.zeros(0, dtype=np.int64)
    ranked = ranker(np.asarray(database), np.asarray(queries), min(k, len(database)))
    ranks = np.full(len(queries), -1, dtype=np.int64)
    for i, row in enumerate(ranked):
        hits = np.flatnonzero(np.isin(row, neighbours[i]))
        if len(hits):
            ranks[i] = hits[0]
    return ranks


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a proportion, in percent; (nan, nan) without trials."""
    if trials <= 0:
        return float("nan"), float("nan")
    p = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    low = 0.0 if successes == 0 else max(centre - half, 0.0)  # exact ends: no rounding outside [0, 1]
    high = 1.0 if successes == trials else min(centre + half, 1.0)
    return 100.0 * float(low), 100.0 * float(high)


def select_queries(
    drive: Places,
    database: Places,
    condition: str,
    count: int,
    radius: float,
    min_spacing: float,
    rules: ConditionRules = ConditionRules(),
) -> np.ndarray:
    """Frames of ``drive`` (its places in driving order) that revisit ``database`` under ``condition``: up
    to ``count`` of them, spread along the drive (`spread_along`)."""
    candidates = np.flatnonzero(query_conditions(drive, database, radius, rules) == condition)
    return spread_along(drive.xy, candidates, count, min_spacing)
