"""The SLAM benchmark's pieces that need no SLAM run: routes, baseline local maps, and the per-system figures."""

import numpy as np
import pytest

from eval.bench.slam import QUICK_ROUTE_FRAMES, benchmark_uri, quick_route_start, route_file
from eval.bench.slam_systems import SystemRun, local_map_spans, system_figures
from eval.metrics.loops import RevisitParams, revisit_windows
from odometry.base.errors import DataError
from odometry.base.geometry import invert, yaw_pose
from odometry.base.pose_files import write_kitti_poses


def _out_and_back(step=1.0, length=300.0, lane=4.0):
    out = [yaw_pose(0.0, [x, 0.0, 0.0]) for x in np.arange(0.0, length, step)]
    back = [yaw_pose(np.pi, [x, lane, 0.0]) for x in np.arange(length, -step / 2, -step)]
    return np.stack(out + back)


def test_named_and_file_routes(tmp_path, monkeypatch):
    route = tmp_path / "kitti_gt_poses" / "00.txt"
    route.parent.mkdir()
    write_kitti_poses(route, _out_and_back()[:10])
    monkeypatch.setenv("LOOPCLOSURE_TEST_DATA", str(tmp_path))
    assert route_file("kitti00") == route.resolve()
    assert route_file(str(route)) == route.resolve()
    uri = benchmark_uri("kitti00", quick=True)
    assert uri.startswith(f"sim:trajectory?poses={route.resolve()}&sensor=hdl64&deskewed=1")
    assert uri.endswith(f"&start=0&frames={QUICK_ROUTE_FRAMES}")  # ten poses: no revisit, from the start
    assert "frames" not in benchmark_uri("kitti00", quick=False)
    with pytest.raises(DataError, match="neither a file nor"):
        route_file(str(tmp_path / "missing.txt"))
    monkeypatch.setenv("LOOPCLOSURE_TEST_DATA", str(tmp_path / "elsewhere"))
    monkeypatch.setattr("eval.bench.slam.ROUTES", {"kitti00": "no/such/00.txt"})
    with pytest.raises(DataError, match="not found"):
        route_file("kitti00")


def test_quick_route_stretch_is_the_one_with_the_most_revisits():
    # 1,000 frames east on new ground, then the out-and-back: only stretches reaching the way back hold revisits.
    lead = np.stack([yaw_pose(0.0, [x, -500.0, 0.0]) for x in np.arange(-1000.0, 0.0, 1.0)])
    poses = np.concatenate([lead, _out_and_back()])
    start = quick_route_start(poses, frames=500, step=50)
    counts = {s: len(revisit_windows(poses[s : s + 500])) for s in range(0, len(poses) - 500 + 1, 50)}
    assert counts[start] == max(counts.values()) > 0 and counts[0] == 0
    assert start == min(s for s, c in counts.items() if c == counts[start])
    assert quick_route_start(poses[:300], frames=500) == 0  # shorter than a stretch: from the start


def test_local_map_spans_replay_the_splitting_rule():
    poses = _out_and_back()
    spans = local_map_spans(poses, 100.0)
    assert spans[0, 0] == 0 and spans[-1, 1] == len(poses) - 1
    assert np.all(spans[1:, 0] == spans[:-1, 1])  # a map starts where the previous one ended
    for first, last in spans[:-1]:
        gaps = np.linalg.norm((invert(poses[first]) @ poses[first + 1 : last + 1])[:, :3, 3], axis=1)
        assert gaps[-1] > 100.0 and np.all(gaps[:-1] <= 100.0)  # it ends at the first frame past 100 m


def test_system_figures_judge_our_loops_and_count_a_baselines_revisits_by_local_map():
    gt = _out_and_back()
    revisit = RevisitParams()
    windows = revisit_windows(gt, revisit)
    odometry = gt.copy()
    odometry[:, 1, 3] += np.linspace(0, 3.0, len(gt))  # drifting sideways
    query, match = np.array([350, 400, 500]), np.array([250, 200, 100])
    relative = np.stack([invert(gt[m]) @ gt[q] for q, m in zip(query, match, strict=True)])
    relative[2] = relative[2] @ yaw_pose(0.0, [3.0, 0.0, 0.0])  # a slide along the road: false
    ours = SystemRun("ours", "ours", "ours", gt, np.column_stack([query, match]), relative, seconds=10.0)
    figures = system_figures(ours, gt, revisit)
    assert figures["ate_ours_m"] == pytest.approx(0.0, abs=1e-9) and figures["fps_ours"] == len(gt) / 10.0
    assert (figures["loops_ours"], figures["false_loops_ours"]) == (3, 1)
    assert figures["missed_revisits_ours"] == len(windows) - 2
    spans = local_map_spans(gt, 100.0)
    k = int(np.flatnonzero((spans[:, 0] <= 400) & (spans[:, 1] >= 400))[0])  # the local map of frame 400
    loop = np.array([[spans[k, 0], spans[1, 0]]])
    baseline = SystemRun("tool", "tool", "kiss-slam", odometry, loop, None, spans[[k]], 20.0)
    figures = system_figures(baseline, gt, revisit)
    assert figures["false_loops_tool"] is None and figures["ate_tool_m"] > 0.1
    inside = [(a, b) for a, b in windows if a <= spans[k, 1] and b >= spans[k, 0]]
    assert figures["missed_revisits_tool"] == len(windows) - len(inside) and len(inside) >= 5
    assert "loops_odometry" not in system_figures(SystemRun("odometry", "o", "odometry", odometry), gt, revisit)
