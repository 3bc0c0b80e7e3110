"""Ground truth from poses, versioned on disk so that every evaluation can be reproduced.

- Retrieval (`retrieval_ground_truth`): for each query position, the database entries within the
  positive radius (true neighbours) and within the non-negative radius (entries that are not negatives).
- Within-sequence loops (`loop_ground_truth`): a frame may close a loop only with frames outside an
  exclusion window (time in seconds, or travelled distance in metres); a pair is a revisit when the two
  positions are within the revisit radius, optionally also requiring a minimum scan overlap. The LoGG3D-Net
  protocol is the default: revisit <= 3 m, non-revisit > 20 m, 30 s exclusion.

Files: ``.json`` (readable) or ``.npz`` (compact), both holding ``schema``, ``kind``, ``params`` and arrays;
`load_ground_truth` checks the schema version, the kind and every array's shape.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from odometry.base.errors import DataError, FileFormatError, LoopClosureError
from odometry.base.files import atomic_write, read_text, write_json
from odometry.base.geometry import cumulative_distance
from odometry.datasets.npy import load_npz

SCHEMA_VERSION = 1


def _positions(values: np.ndarray, name: str) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] not in (2, 3):
        raise DataError(f"{name} positions must be (M, 2) or (M, 3), got shape {values.shape}")
    if len(values) == 0:
        raise DataError(f"{name} holds no position")
    if not np.all(np.isfinite(values)):
        raise DataError(f"{name} positions hold NaN or infinite values")
    return values


def neighbours_within(database: np.ndarray, queries: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each query, the sorted database indices within ``radius`` (KD-tree ball query)."""
    database = _positions(database, "database")
    queries = _positions(queries, "query")
    if database.shape[1] != queries.shape[1]:
        raise DataError(f"database positions are {database.shape[1]}-D, query positions {queries.shape[1]}-D")
    found = cKDTree(database).query_ball_point(queries, r=radius)
    return [np.asarray(sorted(f), dtype=np.int64) for f in found]


@dataclass(frozen=True)
class RetrievalParams:
    """Radii (metres) of a retrieval ground truth: paper values 25 m Oxford, 10 m USyd, 5 m ARVC."""

    positive_radius: float = 25.0
    non_negative_radius: float = 50.0


@dataclass
class RetrievalGroundTruth:
    """True neighbours (positives) and non-negatives of every query in one database."""

    params: RetrievalParams
    positives: list[np.ndarray]
    non_negatives: list[np.ndarray]
    database_size: int

    @property
    def evaluated(self) -> int:
        return sum(len(p) > 0 for p in self.positives)


def retrieval_ground_truth(
    database_positions: np.ndarray, query_positions: np.ndarray, params: RetrievalParams | None = None
) -> RetrievalGroundTruth:
    params = params or RetrievalParams()
    return RetrievalGroundTruth(
        params=params,
        positives=neighbours_within(database_positions, query_positions, params.positive_radius),
        non_negatives=neighbours_within(database_positions, query_positions, params.non_negative_radius),
        database_size=len(database_positions),
    )


@dataclass(frozen=True)
class LoopParams:
    """Within-sequence loop ground truth (LoGG3D-Net protocol by default).

    Attributes:
        revisit_radius: a candidate at most this far (m) is a true loop.
        non_revisit_radius: a detected candidate farther than this (m) is a false positive.
        exclusion_s: candidates must be at least this many seconds older than the query.
        exclusion_m: alternatively (when set), at least this many metres of travel older.
        min_overlap: when set, a revisit also needs this scan overlap (requires an overlap function).
    """

    revisit_radius: float = 3.0
    non_revisit_radius: float = 20.0
    exclusion_s: float = 30.0
    exclusion_m: float | None = None
    min_overlap: float | None = None


@dataclass
class LoopGroundTruth:
    """Per frame: how many earlier frames are candidates, and the true revisit pairs.

    Attributes:
        candidate_end: (M,) the candidates of frame q are frames ``0 .. candidate_end[q] - 1``.
        pairs: (P, 2) ``(query, match)`` frame pairs that are true revisits, ``match < candidate_end[query]``.
        positions: (M, 3) ground-truth positions used.
    """

    params: LoopParams
    candidate_end: np.ndarray
    pairs: np.ndarray
    positions: np.ndarray
    stamps: np.ndarray

    @property
    def is_revisit(self) -> np.ndarray:
        flags = np.zeros(len(self.positions), dtype=bool)
        flags[self.pairs[:, 0]] = True
        return flags

    @property
    def queries(self) -> np.ndarray:
        """Frames that have at least one candidate."""
        return np.flatnonzero(self.candidate_end > 0)


#: ``(query_frame, match_frame) -> overlap in [0, 1]`` of the two scans placed by their ground-truth poses.
OverlapFn = Callable[[int, int], float]


def candidate_window(stamps: np.ndarray, positions: np.ndarray, params: LoopParams) -> np.ndarray:
    """Number of frames before each frame that lie outside its exclusion window (the stamps must rise)."""
    if params.exclusion_m is not None:
        travelled = cumulative_distance(_poses(positions))
        return np.searchsorted(travelled, travelled - params.exclusion_m, side="right")
    stamps = np.asarray(stamps, dtype=np.float64)
    if np.any(np.diff(stamps) < 0):
        raise DataError("frame stamps are not increasing; a time exclusion window needs ordered stamps")
    return np.searchsorted(stamps, stamps - params.exclusion_s, side="right")


def _poses(positions: np.ndarray) -> np.ndarray:
    poses = np.repeat(np.eye(4)[None], len(positions), axis=0)
    poses[:, : positions.shape[1], 3] = positions
    return poses


def loop_ground_truth(
    positions: np.ndarray,
    stamps: np.ndarray,
    params: LoopParams | None = None,
    overlap: OverlapFn | None = None,
) -> LoopGroundTruth:
    """True revisit pairs of one sequence by distance (and optionally overlap) outside the exclusion window."""
    params = params or LoopParams()
    positions = _positions(positions, "sequence")
    stamps = np.asarray(stamps, dtype=np.float64)
    if len(stamps) != len(positions):
        raise DataError(f"{len(stamps)} stamps for {len(positions)} positions")
    if params.min_overlap is not None and overlap is None:
        raise DataError("min_overlap is set but no overlap function was given")
    end = candidate_window(stamps, positions, params)
    tree = cKDTree(positions)
    pairs = []
    for query, near in enumerate(tree.query_ball_point(positions, r=params.revisit_radius)):
        for match in sorted(near):
            if match >= end[query]:
                continue
            if params.min_overlap is not None and overlap(query, match) < params.min_overlap:
                continue
            pairs.append((query, match))
    pairs_array = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return LoopGroundTruth(params, end.astype(np.int64), pairs_array, positions, stamps)


def scan_overlap(points_a: np.ndarray, points_b: np.ndarray, pose_a: np.ndarray, pose_b: np.ndarray, voxel=0.5):
    """Share of scan a's points (placed in the world by ``pose_a``) within ``voxel`` m of scan b's points."""
    world_a = points_a @ pose_a[:3, :3].T + pose_a[:3, 3]
    world_b = points_b @ pose_b[:3, :3].T + pose_b[:3, 3]
    distance, _ = cKDTree(world_b).query(world_a, k=1, distance_upper_bound=voxel)
    return float(np.mean(np.isfinite(distance)))


# --------------------------------------------------------------------------------------------- file IO


@dataclass
class _Schema:
    kind: str
    params: dict
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def _ragged_to_csr(lists: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in lists])]).astype(np.int64)
    values = np.concatenate(lists).astype(np.int64) if lists and offsets[-1] else np.zeros(0, dtype=np.int64)
    return offsets, values


def _csr_to_ragged(offsets: np.ndarray, values: np.ndarray) -> list[np.ndarray]:
    if len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != len(values) or (np.diff(offsets) < 0).any():
        raise ValueError(f"offsets {offsets[:4].tolist()}... do not index the {len(values)} values in order")
    return [values[a:b] for a, b in zip(offsets[:-1], offsets[1:], strict=True)]


def _to_schema(gt: RetrievalGroundTruth | LoopGroundTruth) -> _Schema:
    if isinstance(gt, RetrievalGroundTruth):
        pos_off, pos = _ragged_to_csr(gt.positives)
        nn_off, nn = _ragged_to_csr(gt.non_negatives)
        arrays = {"positive_offsets": pos_off, "positives": pos, "non_negative_offsets": nn_off, "non_negatives": nn}
        params = {**asdict(gt.params), "database_size": gt.database_size}
        return _Schema("retrieval", params, arrays)
    arrays = {"candidate_end": gt.candidate_end, "pairs": gt.pairs, "positions": gt.positions, "stamps": gt.stamps}
    return _Schema("loops", asdict(gt.params), arrays)


def save_ground_truth(path: str | PathLike[str], gt: RetrievalGroundTruth | LoopGroundTruth) -> Path:
    """Write ``gt`` as ``.json`` or ``.npz`` (by the suffix) with the schema version and its parameters."""
    path = Path(path)
    schema = _to_schema(gt)
    header = {"schema": SCHEMA_VERSION, "kind": schema.kind, "params": schema.params}
    if path.suffix == ".json":
        write_json(path, {**header, "arrays": schema.arrays}, indent=None)
    elif path.suffix == ".npz":
        with atomic_write(path, "wb") as handle:
            np.savez_compressed(handle, header=np.array(json.dumps(header)), **schema.arrays)
    else:
        raise FileFormatError("ground-truth files must end in .json or .npz", path=path)
    return path


_EXPECTED = {
    "retrieval": {"positive_offsets": 1, "positives": 1, "non_negative_offsets": 1, "non_negatives": 1},
    "loops": {"candidate_end": 1, "pairs": 2, "positions": 2, "stamps": 1},
}


def _read_schema(path: Path) -> _Schema:
    if not path.is_file():
        raise FileFormatError("ground-truth file does not exist", path=path)
    try:
        if path.suffix == ".json":
            header = json.loads(read_text(path, "ground-truth file"))
            stored = header.get("arrays", {}) if isinstance(header, dict) else {}
            arrays = {k: np.asarray(v) for k, v in stored.items()} if isinstance(stored, dict) else {}
        elif path.suffix == ".npz":
            arrays = load_npz(path, "ground-truth file")
            header = json.loads(str(arrays.pop("header")))
        else:
            raise FileFormatError("ground-truth files must end in .json or .npz", path=path)
    except LoopClosureError:
        raise
    except (ValueError, KeyError, OSError) as err:
        raise FileFormatError(f"not a ground-truth file: {err}", path=path) from None
    if not isinstance(header, dict) or header.get("schema") != SCHEMA_VERSION:
        found = header.get("schema") if isinstance(header, dict) else None
        raise FileFormatError(f"ground-truth schema {found!r}, this version reads {SCHEMA_VERSION}", path=path)
    kind = header.get("kind")
    if kind not in _EXPECTED:
        raise FileFormatError(f"unknown ground-truth kind {kind!r}", path=path)
    for name, ndim in _EXPECTED[kind].items():
        if name not in arrays:
            raise FileFormatError(f"missing array {name!r}", path=path)
        if arrays[name].ndim != ndim and arrays[name].size:
            raise FileFormatError(f"array {name!r} has {arrays[name].ndim} dimensions, expected {ndim}", path=path)
        if arrays[name].size and arrays[name].dtype.kind not in "iuf":
            raise FileFormatError(f"array {name!r} holds {arrays[name].dtype} values, expected numbers", path=path)
    return _Schema(kind, header.get("params", {}), arrays)


def load_ground_truth(path: str | PathLike[str]) -> RetrievalGroundTruth | LoopGroundTruth:
    """Read a file written by `save_ground_truth`; raises `FileFormatError` on any layout or version problem."""
    path = Path(path)
    schema = _read_schema(path)
    a, params = schema.arrays, dict(schema.params)
    try:
        if schema.kind == "retrieval":
            size = int(params.pop("database_size"))
            gt = RetrievalGroundTruth(
                RetrievalParams(**params),
                _csr_to_ragged(a["positive_offsets"].astype(np.int64), a["positives"].astype(np.int64)),
                _csr_to_ragged(a["non_negative_offsets"].astype(np.int64), a["non_negatives"].astype(np.int64)),
                size,
            )
            if any(len(p) and (p.max() >= size or p.min() < 0) for p in gt.positives):
                raise FileFormatError("a positive index lies outside the database", path=path)
            return gt
        pairs = a["pairs"].astype(np.int64).reshape(-1, 2)
        positions = a["positions"].astype(np.float64)
        if len(a["candidate_end"]) != len(positions) or len(a["stamps"]) != len(positions):
            raise FileFormatError("candidate_end, stamps and positions have different lengths", path=path)
        if len(pairs) and pairs.max() >= len(positions):
            raise FileFormatError("a loop pair names a frame beyond the positions", path=path)
        return LoopGroundTruth(
            LoopParams(**params), a["candidate_end"].astype(np.int64), pairs, positions, a["stamps"].astype(float)
        )
    except LoopClosureError:
        raise
    except (TypeError, ValueError, IndexError) as err:
        raise FileFormatError(f"ground-truth parameters or arrays do not fit this version: {err}", path=path) from None


__all__ = [
    "SCHEMA_VERSION",
    "LoopGroundTruth",
    "LoopParams",
    "RetrievalGroundTruth",
    "RetrievalParams",
    "candidate_window",
    "load_ground_truth",
    "loop_ground_truth",
    "neighbours_within",
    "retrieval_ground_truth",
    "save_ground_truth",
    "scan_overlap",
]
