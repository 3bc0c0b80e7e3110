"""Reading a SLAM run folder (what ``loopclosure slam`` writes) for evaluation.

Layout: ``poses_kitti.txt``, ``poses_tum.txt``, ``loops.csv`` (query_keyframe, match_keyframe, query_frame,
match_frame, descriptor_distance, rmse, inlier_ratio, accepted, reason, then T_match_query as t00..t23; the
``rmse`` column is read under its older name ``fitness`` too),
``graph.g2o``, ``map.ply``, ``summary.json``, ``trajectory.png`` and, when available, ``gt_poses_kitti.txt``.
An odometry-only trajectory (before loop closure) is read from ``odometry_poses_kitti.txt`` when present.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from loopclosure.slam.outputs import LOOP_COLUMNS
from odometry.base.errors import FileFormatError
from odometry.base.files import read_text
from odometry.base.pose_files import read_kitti_poses, read_tum_poses

_INT_COLUMNS = ("query_keyframe", "match_keyframe", "query_frame", "match_frame")
_FLOAT_COLUMNS = ("descriptor_distance", "rmse", "inlier_ratio")
#: Column names of older run folders -> today's.
_RENAMED = {"fitness": "rmse"}
_TRUE = {"1", "true", "True", "yes"}
_FALSE = {"0", "false", "False", "no"}


@dataclass
class LoopTable:
    """loops.csv as arrays: one row per tried closure."""

    query_keyframe: np.ndarray
    match_keyframe: np.ndarray
    query_frame: np.ndarray
    match_frame: np.ndarray
    descriptor_distance: np.ndarray
    rmse: np.ndarray
    inlier_ratio: np.ndarray
    accepted: np.ndarray
    reason: list[str]
    T_match_query: np.ndarray

    def __len__(self) -> int:
        return len(self.accepted)

    @property
    def accepted_frames(self) -> np.ndarray:
        """(K, 2) ``(query_frame, match_frame)`` of the accepted closures."""
        return np.column_stack([self.query_frame, self.match_frame])[self.accepted].reshape(-1, 2)

    def accepted_loops(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Query frames, match frames and ``T_match_query`` of the accepted closures (`eval.metrics.loops`)."""
        return self.query_frame[self.accepted], self.match_frame[self.accepted], self.T_match_query[self.accepted]


def read_loops_csv(path: str | PathLike[str]) -> LoopTable:
    """Parse loops.csv, checking the header and every value; `FileFormatError` names the line at fault."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError("loops file does not exist", path=path)
    with io.StringIO(read_text(path, "loops file"), newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise FileFormatError("loops file is empty (no header)", path=path)
        header = [_RENAMED.get(h.strip(), h.strip()) for h in header]
        missing = [c for c in LOOP_COLUMNS if c not in header]
        if missing:
            raise FileFormatError(f"loops file lacks columns {', '.join(missing)} (header: {header})", path=path)
        col = {name: header.index(name) for name in LOOP_COLUMNS}
        values: dict[str, list] = {name: [] for name in LOOP_COLUMNS}
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise FileFormatError(f"line {line_no} has {len(row)} fields, the header {len(header)}", path=path)
            for name in LOOP_COLUMNS:
                values[name].append(_parse(row[col[name]].strip(), name, line_no, path))
    matrices = np.repeat(np.eye(4)[None], len(values["accepted"]), axis=0)
    if len(values["accepted"]):
        matrices[:, :3, :4] = np.array(
            [[values[f"t{r}{c}"][i] for r in range(3) for c in range(4)] for i in range(len(values["accepted"]))]
        ).reshape(-1, 3, 4)
    return LoopTable(
        *(np.asarray(values[c], dtype=np.int64) for c in _INT_COLUMNS),
        *(np.asarray(values[c], dtype=np.float64) for c in _FLOAT_COLUMNS),
        np.asarray(values["accepted"], dtype=bool),
        values["reason"],
        matrices,
    )


def _parse(text: str, name: str, line_no: int, path: Path):
    try:
        if name in _INT_COLUMNS:
            return int(text)
        if name == "accepted":
            if text in _TRUE or text in _FALSE:
                return text in _TRUE
            raise ValueError(f"not a boolean: {text!r}")
        if name == "reason":
            return text
        return float(text)
    except ValueError as err:
        raise FileFormatError(f"line {line_no} column {name}: {err}", path=path) from None


@dataclass
class RunFolder:
    path: Path
    poses: np.ndarray
    stamps: np.ndarray | None
    loops: LoopTable | None
    summary: dict
    gt_poses: np.ndarray | None
    odometry_poses: np.ndarray | None


def read_run(run_dir: str | PathLike[str], gt_poses: str | PathLike[str] | None = None) -> RunFolder:
    """Read a run folder; ``gt_poses`` (a KITTI pose file) overrides the folder's ``gt_poses_kitti.txt``."""
    root = Path(run_dir)
    if not root.is_dir():
        raise FileFormatError("run folder does not exist", path=root)
    poses_file = root / "poses_kitti.txt"
    if not poses_file.is_file():
        raise FileFormatError("run folder has no poses_kitti.txt: not a `loopclosure slam` output", path=root)
    poses = read_kitti_poses(poses_file)
    stamps = read_tum_poses(root / "poses_tum.txt")[0] if (root / "poses_tum.txt").is_file() else None
    loops = read_loops_csv(root / "loops.csv") if (root / "loops.csv").is_file() else None
    summary = {}
    if (root / "summary.json").is_file():
        try:
            summary = json.loads(read_text(root / "summary.json", "summary"))
        except json.JSONDecodeError as err:
            raise FileFormatError(f"summary.json is not JSON: {err}", path=root / "summary.json") from None
        if not isinstance(summary, dict):
            raise FileFormatError("summary.json is not a JSON object", path=root / "summary.json")
    gt_file = Path(gt_poses) if gt_poses is not None else root / "gt_poses_kitti.txt"
    gt = read_kitti_poses(gt_file) if gt_file.is_file() or gt_poses is not None else None
    odometry_file = root / "odometry_poses_kitti.txt"
    odometry = read_kitti_poses(odometry_file) if odometry_file.is_file() else None
    return RunFolder(root, poses, stamps, loops, summary, gt, odometry)


__all__ = ["LOOP_COLUMNS", "LoopTable", "RunFolder", "read_loops_csv", "read_run"]
