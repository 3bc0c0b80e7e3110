"""Reports (SLAM run folder, simulated sequence, simulated sessions) and the loopclosure-eval commands."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from eval.cli import app
from eval.groundtruth import LoopParams, loop_ground_truth
from eval.metrics.loops import revisit_windows
from eval.report import run_report, sequence_report, sessions_report
from eval.runfiles import LOOP_COLUMNS, read_loops_csv
from odometry.base.errors import FileFormatError
from odometry.base.geometry import invert, yaw_pose
from odometry.base.pose_files import write_kitti_poses, write_tum_poses
from odometry.base.trajectory_metrics import ate

sys.path.insert(0, str(Path(__file__).parent))
from toy_descriptor import HistogramDescriptor  # noqa: E402

runner = CliRunner()


def _sim_available() -> None:
    try:
        import odometry.sim  # noqa: F401
        from odometry.sim import open_sessions  # noqa: F401
    except ImportError as err:
        pytest.skip(f"the sim: scheme is not available yet: {err}")


def _assert_pngs(folder: Path, names: list[str]) -> None:
    report = (folder / "report.md").read_text()
    for name in names:
        path = folder / name
        assert path.is_file() and path.stat().st_size > 10_000, name  # a real figure, not an empty canvas
        assert f"]({name})" in report, name


def _square_loop(count=300, side=60.0):
    """Two laps of a square: the second lap revisits the first."""
    perimeter = np.linspace(0, 2 * 4 * side, count) % (4 * side)
    poses = []
    for s in perimeter:
        edge, along = int(s // side), s % side
        corners = [(0, 0), (side, 0), (side, side), (0, side)]
        x0, y0 = corners[edge]
        dx, dy = [(1, 0), (0, 1), (-1, 0), (0, -1)][edge]
        poses.append(yaw_pose(edge * np.pi / 2, [x0 + dx * along, y0 + dy * along, 0.0]))
    return np.stack(poses)


def _write_run(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gt = _square_loop()
    rng = np.random.default_rng(0)
    drift = np.cumsum(rng.normal(scale=0.02, size=(len(gt), 3)), axis=0)
    odometry = gt.copy()
    odometry[:, :3, 3] += drift
    optimised = gt.copy()
    optimised[:, :3, 3] += drift * 0.1
    stamps = np.arange(len(gt)) * 0.5
    folder.mkdir(parents=True)
    write_kitti_poses(folder / "poses_kitti.txt", optimised)
    write_tum_poses(folder / "poses_tum.txt", stamps, optimised)
    write_kitti_poses(folder / "odometry_poses_kitti.txt", odometry)
    write_kitti_poses(folder / "gt_poses_kitti.txt", gt)
    (folder / "summary.json").write_text(json.dumps({"frames": len(gt)}))
    rows = [
        (0, 0, 160, 10, 0.10, 0.9, 0.8, "true", "accepted"),
        (1, 1, 200, 50, 0.12, 0.9, 0.7, "true", "accepted"),
        (2, 2, 220, 140, 0.30, 0.2, 0.1, "false", "low fitness"),
        (3, 3, 260, 20, 0.15, 0.8, 0.6, "true", "accepted"),
    ]
    # The first two accepted loops carry the ground truth's relative pose, the last one is 2 m off.
    wrong = {260: yaw_pose(0.0, [2.0, 0.0, 0.0])}
    with open(folder / "loops.csv", "w") as handle:
        handle.write(",".join(LOOP_COLUMNS) + "\n")
        for row in rows:
            relative = invert(gt[row[3]]) @ gt[row[2]] @ wrong.get(row[2], np.eye(4))
            handle.write(",".join(map(str, row)) + "," + ",".join(repr(float(v)) for v in relative[:3].ravel()) + "\n")
    return gt, odometry, optimised


def test_run_report_writes_tables_and_plots(tmp_path):
    gt, odometry, optimised = _write_run(tmp_path / "run")
    path = run_report(tmp_path / "run")
    figures = json.loads((path.parent / "figures.json").read_text())
    assert figures["trajectory/odometry only"]["ate_rmse_m"] == pytest.approx(ate(gt, odometry)["rmse"])
    assert figures["trajectory/odometry only"]["ate_sim3_rmse_m"] == pytest.approx(ate(gt, odometry, "sim3")["rmse"])
    assert figures["trajectory/with loop closure"]["ate_rmse_m"] < figures["trajectory/odometry only"]["ate_rmse_m"]
    closures = figures["loops"]["against_ground_truth"]
    assert (closures["accepted"], closures["true"], closures["false"]) == (3, 2, 1)
    assert closures["revisits"] == len(revisit_windows(gt)) > 0
    assert closures["missed_revisits"] == closures["revisits"] - 2  # frames 160 and 200 lie in two windows
    assert figures["loops"]["rejected"] == {"low fitness": 1}
    _assert_pngs(path.parent, ["trajectories.png"])


def test_cli_trajectory_loops_and_report(tmp_path):
    gt, _, optimised = _write_run(tmp_path / "run")
    run = tmp_path / "run"
    out = runner.invoke(
        app,
        [
            "trajectory",
            "--gt",
            str(run / "gt_poses_kitti.txt"),
            "--est",
            str(run / "poses_kitti.txt"),
            "--align",
            "sim3",
            "--json",
            str(tmp_path / "t.json"),
            "--plot",
            str(tmp_path / "t.png"),
        ],
    )
    assert out.exit_code == 0, out.output
    figures = json.loads((tmp_path / "t.json").read_text())
    assert figures["ate_rmse_m"] == pytest.approx(ate(gt, optimised, "sim3")["rmse"])
    assert figures["align"] == "sim3" and figures["poses"] == len(gt)
    assert "KITTI t %" in out.output and (tmp_path / "t.png").stat().st_size > 10_000

    out = runner.invoke(app, ["loops", str(run), "--json", str(tmp_path / "l.json")])  # the run's own ground truth
    assert out.exit_code == 0, out.output
    loops = json.loads((tmp_path / "l.json").read_text())
    assert loops["tried"] == 4 and loops["closures"]["accepted"] == 3 and loops["closures"]["false"] == 1
    # Candidates are ranked by descriptor distance: the threshold is a distance, never negative.
    assert loops["candidates_by_descriptor_distance"]["f1max_threshold"] > 0
    (run / "gt_poses_kitti.txt").rename(tmp_path / "gt.txt")
    out = runner.invoke(app, ["loops", str(run)])
    assert out.exit_code == 2 and "--gt-poses" in out.output
    out = runner.invoke(app, ["loops", str(run), "--gt-poses", str(tmp_path / "gt.txt")])
    assert out.exit_code == 0, out.output
    (tmp_path / "gt.txt").rename(run / "gt_poses_kitti.txt")

    out = runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "rep")])
    assert out.exit_code == 0, out.output
    assert (tmp_path / "rep" / "report.md").is_file()
    reported = json.loads((tmp_path / "rep" / "figures.json").read_text())["loops"]["against_ground_truth"]
    assert reported == loops["closures"]


def test_cli_reports_bad_input_clearly(tmp_path):
    gt = _square_loop(50)
    stamps = np.arange(50) * 0.1
    write_tum_poses(tmp_path / "gt.txt", stamps, gt)
    write_tum_poses(tmp_path / "late.txt", stamps + 500.0, gt)
    out = runner.invoke(app, ["trajectory", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "late.txt")])
    assert out.exit_code == 2 and "do not share a clock" in " ".join(out.output.split())
    write_kitti_poses(tmp_path / "a.txt", gt)
    write_kitti_poses(tmp_path / "b.txt", gt[:40])
    out = runner.invoke(app, ["trajectory", "--gt", str(tmp_path / "a.txt"), "--est", str(tmp_path / "b.txt")])
    assert out.exit_code == 2 and "different lengths" in " ".join(out.output.split())
    (tmp_path / "loops.csv").write_text("query_frame,match_frame\n1,2\n")
    out = runner.invoke(app, ["loops", str(tmp_path / "loops.csv"), "--gt-poses", str(tmp_path / "a.txt")])
    assert out.exit_code == 2 and "lacks columns" in " ".join(out.output.split())


def test_loops_csv_with_wrong_values_raises(tmp_path):
    header = ",".join(LOOP_COLUMNS)
    good = "0,0,10,1,0.1,0.9,0.8,true,accepted," + ",".join(["0"] * 12)
    (tmp_path / "ok.csv").write_text(f"{header}\n{good}\n")
    assert read_loops_csv(tmp_path / "ok.csv").accepted_frames.tolist() == [[10, 1]]
    (tmp_path / "short.csv").write_text(f"{header}\n0,0,10\n")
    with pytest.raises(FileFormatError, match="line 2 has 3 fields"):
        read_loops_csv(tmp_path / "short.csv")
    (tmp_path / "word.csv").write_text(f"{header}\n{good.replace('true', 'maybe')}\n")
    with pytest.raises(FileFormatError, match="column accepted"):
        read_loops_csv(tmp_path / "word.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(FileFormatError, match="empty"):
        read_loops_csv(tmp_path / "empty.csv")


def test_sequence_report_on_a_simulated_town(tmp_path):
    _sim_available()
    from loopclosure.descriptor import load_descriptor
    from odometry.datasets import open_sequence

    sequence = open_sequence("sim:town?seed=2&sensor=vlp16&length_m=800")
    params = LoopParams(revisit_radius=6.0, exclusion_s=30.0)
    truth = loop_ground_truth(sequence.positions, sequence.stamps, params)
    assert len(truth.pairs), "this town must revisit a place"
    revisits = truth.pairs[:: max(1, len(truth.pairs) // 4)][:4]
    frames = np.unique(np.r_[revisits.ravel(), np.arange(0, len(sequence), 150)])
    descriptors = {"scancontext": load_descriptor("scancontext"), "histogram": HistogramDescriptor()}
    path = sequence_report(sequence, descriptors, tmp_path / "seq", params=params, clusters=4, frames=frames)
    figures = json.loads((path.parent / "figures.json").read_text())
    for name in descriptors:
        assert 0 <= figures[f"loops/{name}"]["f1max"] <= 1 and figures[f"loops/{name}"]["revisit_queries"] > 0
    _assert_pngs(
        path.parent,
        ["pr_curves.png", "trajectory.png", *(f"{k}_{d}.png" for k in ("distances", "clusters") for d in descriptors)],
    )


def test_sessions_report_on_a_simulated_campus(tmp_path):
    _sim_available()
    from loopclosure.descriptor import load_descriptor
    from odometry.sim import open_sessions

    sessions = open_sessions("sim:campus?sessions=2&length_m=60&sensor=vlp16")
    descriptors = {"scancontext": load_descriptor("scancontext"), "histogram": HistogramDescriptor()}
    path = sessions_report(sessions, descriptors, tmp_path / "sess", radius=10.0, every=10)
    figures = json.loads((path.parent / "figures.json").read_text())
    assert len(figures["retrieval/scancontext"]["pairs"]) == 2
    assert 0 < figures["retrieval/scancontext"]["recall_at_1"] <= 100
    _assert_pngs(path.parent, ["recall_at_n.png", "sessions.png"])


def test_cli_trajectory_json_is_strict_for_a_path_without_kitti_segments(tmp_path):
    gt = _square_loop(count=40, side=10.0)  # 80 m: shorter than the shortest KITTI segment
    est = gt.copy()
    est[:, 0, 3] += np.linspace(0.0, 0.5, len(gt))
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    out = runner.invoke(
        app,
        [
            "trajectory",
            "--gt",
            str(tmp_path / "gt.txt"),
            "--est",
            str(tmp_path / "est.txt"),
            "--json",
            str(tmp_path / "t.json"),
        ],
    )
    assert out.exit_code == 0, out.output

    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    figures = json.loads((tmp_path / "t.json").read_text(), parse_constant=refuse)
    assert figures["kitti_segments"] == 0 and figures["kitti_t_pct"] is None
    assert figures["ate_rmse_m"] == pytest.approx(ate(gt, est)["rmse"])
