"""kiss-slam and MapClosures as subprocesses on a KITTI-layout folder, their outputs parsed."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from eval.baselines import venv
from eval.baselines.common import BaselineResult, BaselineUnavailable, newest, progress_seconds, run_tool
from odometry.base.errors import FileFormatError, LoopClosureError
from odometry.base.geometry import invert
from odometry.base.pose_files import read_kitti_poses
from odometry.datasets.kitti import read_calib_tr

#: Longest run allowed per tool (s).
TIMEOUT_S = 3600.0


def run_kiss_slam(root: Path, seq: str, out_dir: Path, create_venv: bool = True) -> BaselineResult:
    """``kiss_slam_pipeline ROOT --dataloader kitti --sequence SEQ``; closures are local-map pairs of its graph.

    It writes ``slam_output/<timestamp>/`` in its working directory: ``<seq>_poses_kitti.txt`` (cam0 frame,
    calibrated with ``Tr``), ``<seq>_gt_kitti.txt``, TUM and ``.npy`` copies, ``trajectory.g2o`` (one vertex per
    scan) and ``local_maps/local_map_graph.g2o`` (one vertex per local map; its loop edges are the closures).
    """
    exe = venv.tool("kiss_slam_pipeline", create_venv)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = run_tool([str(exe), str(root), "--dataloader", "kitti", "--sequence", seq], out_dir, TIMEOUT_S)
    poses_file = newest(out_dir, f"{seq}_poses_kitti.txt")
    graph = poses_file.parent / "local_maps" / "local_map_graph.g2o"
    closures = read_g2o_closures(graph) if graph.is_file() else np.zeros((0, 2), dtype=np.int64)
    return BaselineResult(
        "kiss-slam 0.0.2",
        read_kitti_poses(poses_file),
        closures,
        "local map",
        run.seconds,
        progress_seconds(run.output),
        poses_file.parent,
    )


def run_map_closures(root: Path, seq: str, out_dir: Path, create_venv: bool = True) -> BaselineResult:
    """``map_closure_pipeline ROOT OUT --dataloader kitti --sequence SEQ``: KISS-ICP poses and map closures.

    It writes ``OUT/<seq>_results/<timestamp>/``: ``kiss_poses_kitti.txt`` (its KISS-ICP odometry in the
    *LiDAR* frame, first scan at the origin, not calibrated), ``map_closures.txt``, ``database.bin``,
    ``ground_alignment_transforms.npy`` and ``config``. The poses are moved to cam0 here like kiss-slam's.
    """
    exe = venv.tool("map_closure_pipeline", create_venv)
    out_dir.mkdir(parents=True, exist_ok=True)
    command = [str(exe), str(root), str(out_dir), "--dataloader", "kitti", "--sequence", seq]
    run = run_tool(command, out_dir, TIMEOUT_S)
    poses_file = newest(out_dir, "kiss_poses_kitti.txt")
    tr = read_calib_tr(root / "sequences" / seq / "calib.txt")
    poses = tr @ read_kitti_poses(poses_file) @ invert(tr)
    closures = read_map_closures(poses_file.parent / "map_closures.txt")
    return BaselineResult(
        "map_closures 2.2.0",
        poses,
        closures,
        "local map",
        run.seconds,
        progress_seconds(run.output),
        poses_file.parent,
    )


def read_map_closures(path: Path) -> np.ndarray:
    """``map_closures.txt`` (``np.savetxt`` of rows ``ref query`` + the 4x4 pose row-major; empty without
    closures); returns the (K, 2) local-map id pairs."""
    if not path.is_file():
        raise BaselineUnavailable(f"map_closure_pipeline wrote no {path.name} in {path.parent}")
    values = np.loadtxt(path, ndmin=2) if path.stat().st_size else np.zeros((0, 18))
    if values.shape[1] != 18:
        raise FileFormatError(f"expected 18 values per closure (2 ids + 4x4 pose), got {values.shape[1]}", path=path)
    return values[:, :2].astype(np.int64)


def read_g2o_closures(path: Path) -> np.ndarray:
    """Edges between non-consecutive vertices of a g2o graph: the loop closures of a local-map graph."""
    pairs = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and parts[0].startswith("EDGE_SE3") and abs(int(parts[1]) - int(parts[2])) > 1:
            pairs.append((int(parts[1]), int(parts[2])))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


RUNNERS: dict[str, Callable[..., BaselineResult]] = {"kiss-slam": run_kiss_slam, "map_closures": run_map_closures}
TOOLS: dict[str, str] = {"kiss-slam": "kiss_slam_pipeline", "map_closures": "map_closure_pipeline"}


def run_baseline(name: str, root: Path, seq: str, out_dir: Path, create_venv: bool = True) -> BaselineResult:
    """Run one baseline; a failure (no environment, the tool failed, unreadable output) gives a skipped result
    carrying the reason."""
    try:
        return RUNNERS[name](root, seq, out_dir, create_venv)
    except LoopClosureError as err:
        return BaselineResult(name, skipped=str(err))
