"""kiss-slam and MapClosures as subprocesses on a KITTI-layout folder, their outputs parsed."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from eval.baselines import venv
from eval.baselines.common import BaselineResult, BaselineUnavailable, newest, run_tool
from loopclosure.geometry import read_kitti_poses

#: Longest run allowed per tool (s).
TIMEOUT_S = 3600.0


def run_kiss_slam(root: Path, seq: str, out_dir: Path, create_venv: bool = True) -> BaselineResult:
    """``kiss_slam_pipeline ROOT --dataloader kitti --sequence SEQ``; closures are local-map pairs of its graph."""
    exe = venv.tool("kiss_slam_pipeline", create_venv)
    out_dir.mkdir(parents=True, exist_ok=True)
    seconds = run_tool([str(exe), str(root), "--dataloader", "kitti", "--sequence", seq], out_dir, TIMEOUT_S)
    poses = read_kitti_poses(newest(out_dir, "*poses_kitti.txt", exclude="gt"))
    graph = [p for p in out_dir.rglob("local_map_graph.g2o") if p.is_file()]
    closures = read_g2o_closures(max(graph, key=lambda p: p.stat().st_mtime)) if graph else np.zeros((0, 2), int)
    return BaselineResult("kiss-slam 0.0.2", poses, closures, "local map", seconds, out_dir)


def run_map_closures(root: Path, seq: str, out_dir: Path, create_venv: bool = True) -> BaselineResult:
    """``map_closure_pipeline ROOT OUT --dataloader kitti --sequence SEQ``: KISS-ICP poses and map closures."""
    exe = venv.tool("map_closure_pipeline", create_venv)
    out_dir.mkdir(parents=True, exist_ok=True)
    command = [str(exe), str(root), str(out_dir), "--dataloader", "kitti", "--sequence", seq]
    seconds = run_tool(command, out_dir, TIMEOUT_S)
    poses = read_kitti_poses(newest(out_dir, "kiss_poses_kitti.txt"))
    closures = read_map_closures(newest(out_dir, "map_closures.txt"))
    return BaselineResult("map_closures 2.2.0", poses, closures, "local map", seconds, out_dir)


def read_map_closures(path: Path) -> np.ndarray:
    """``map_closures.txt``: rows of ``source target`` + 16 pose values; returns the (K, 2) id pairs."""
    from loopclosure.errors import FileFormatError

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
    """Run one baseline; a failure gives a skipped result carrying the reason."""
    try:
        return RUNNERS[name](root, seq, out_dir, create_venv)
    except BaselineUnavailable as err:
        return BaselineResult(name, skipped=str(err))
