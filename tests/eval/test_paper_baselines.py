"""paper-tables on a USyd-layout folder written here, and the baseline runners' parsing and skip paths."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from eval.baselines import venv
from eval.baselines.common import BaselineUnavailable
from eval.baselines.runners import read_g2o_closures, read_map_closures, run_baseline
from eval.cli import app
from eval.paper import OXFORD_BOXES, in_boxes, paper_tables
from eval.protocols.pnv import Run, evaluate_runs
from odometry.base.errors import FileFormatError

sys.path.insert(0, str(Path(__file__).parent))
from toy_descriptor import HistogramDescriptor  # noqa: E402

runner = CliRunner()


def _scene(position: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points of pillars on a 10 m grid, seen from ``position``: nearby scans look alike."""
    grid = np.stack(np.meshgrid(np.arange(-40, 200, 10.0), np.arange(-40, 40, 10.0)), -1).reshape(-1, 2)
    heights = 1 + (np.abs(np.sin(grid[:, 0] * 0.37) * 5 + np.cos(grid[:, 1] * 0.21) * 3))
    points = []
    for (x, y), h in zip(grid, heights, strict=True):
        z = rng.uniform(0, h, 40)
        points.append(np.column_stack([x + rng.normal(0, 0.3, 40), y + rng.normal(0, 0.3, 40), z]))
    cloud = np.concatenate(points)
    cloud[:, :2] -= position
    return cloud[np.linalg.norm(cloud[:, :2], axis=1) < 40]


def _write_usyd(root: Path, weeks=2, scans=12) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    all_positions = []
    for week in range(weeks):
        folder = root / "weeks" / f"output_week{week + 1:02d}"
        scan_dir = folder / "pointclouds_with_locations_5m"
        scan_dir.mkdir(parents=True)
        positions = np.column_stack([np.arange(scans) * 12.0 + rng.normal(0, 1, scans), rng.normal(0, 1, scans)])
        lines = ["timestamp,northing,easting"]
        for i, p in enumerate(positions):
            stamp = 1_500_000_000 + week * 10_000 + i
            cloud = _scene(p, rng)
            np.column_stack([cloud, rng.random(len(cloud))]).astype(np.float32).tofile(scan_dir / f"{stamp}.bin")
            lines.append(f"{stamp},{p[0]},{p[1]}")
        (folder / f"pointcloud_locations_5m_week_{week + 1:02d}.csv").write_text("\n".join(lines) + "\n")
        all_positions.append(np.column_stack([positions, np.zeros(scans)]))
    return all_positions


def test_paper_tables_on_a_usyd_layout(tmp_path):
    positions = _write_usyd(tmp_path / "USyd")
    tables = paper_tables({"toy": HistogramDescriptor}, {"usyd": tmp_path / "USyd"})
    cell = tables.training["usyd"]["toy"]
    assert "every scan is a query" in cell.note
    from odometry.datasets import open_sequence

    runs = []
    for week, pos in enumerate(positions, start=1):
        sequence = open_sequence(f"usyd:{tmp_path / 'USyd'}?week={week:02d}")
        descriptors = np.stack([HistogramDescriptor().describe(f.points) for f in sequence])
        np.testing.assert_allclose(sequence.positions, pos, atol=1e-6)
        runs.append(Run(sequence.name, descriptors, sequence.positions))
    expected = evaluate_runs(runs, radius=10.0)  # the paper's USyd radius
    assert cell.recall_at_1 == pytest.approx(expected.recall_at_1)
    assert cell.recall_at_1_percent == pytest.approx(expected.one_percent)
    assert 0 < cell.recall_at_1 <= 100


def test_paper_tables_cli_prints_and_writes_json(tmp_path):
    _write_usyd(tmp_path / "USyd", scans=6)
    out = runner.invoke(
        app,
        [
            "paper-tables",
            "--model",
            "SC=scancontext",
            "--usyd",
            str(tmp_path / "USyd"),
            "--json",
            str(tmp_path / "p.json"),
        ],
    )
    assert out.exit_code == 0, out.output
    figures = json.loads((tmp_path / "p.json").read_text())
    assert 0 <= figures["training"]["usyd"]["SC"]["recall_at_1"] <= 100
    assert "training results: usyd" in out.output
    out = runner.invoke(app, ["paper-tables", "--model", "SC=scancontext", "--usyd", str(tmp_path / "missing")])
    assert out.exit_code == 2 and "no run folder" in " ".join(out.output.split())


def test_oxford_boxes_select_the_benchmark_test_regions():
    north, east, _ = OXFORD_BOXES[0]
    positions = np.array([[north, east], [north + 149, east - 149], [north + 151, east], [0.0, 0.0]])
    np.testing.assert_array_equal(in_boxes(positions, OXFORD_BOXES), [True, True, False, False])


def test_baseline_output_parsers(tmp_path):
    rows = np.hstack([np.array([[3, 0], [7, 2]]), np.tile(np.eye(4).ravel(), (2, 1))])
    np.savetxt(tmp_path / "map_closures.txt", rows)
    np.testing.assert_array_equal(read_map_closures(tmp_path / "map_closures.txt"), [[3, 0], [7, 2]])
    np.savetxt(tmp_path / "bad.txt", rows[:, :10])
    with pytest.raises(FileFormatError, match="18 values"):
        read_map_closures(tmp_path / "bad.txt")
    (tmp_path / "graph.g2o").write_text(
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1\nEDGE_SE3:QUAT 1 2 1 0 0 0 0 0 1\n"
        "EDGE_SE3:QUAT 0 5 0 0 0 0 0 0 1\nFIX 0\n"
    )
    np.testing.assert_array_equal(read_g2o_closures(tmp_path / "graph.g2o"), [[0, 5]])


def test_baseline_without_its_environment_is_skipped_with_a_reason(tmp_path, monkeypatch):
    monkeypatch.setenv("LOOPCLOSURE_BASELINES_VENV", str(tmp_path / "no-venv"))
    result = run_baseline("kiss-slam", tmp_path, "00", tmp_path / "out", create_venv=False)
    assert not result.ok and "not installed" in result.skipped and "--create-venv" in result.skipped
    with pytest.raises(BaselineUnavailable, match="not installed"):
        venv.tool("map_closure_pipeline", create=False)


def test_compare_wires_our_runs_and_skips_missing_baselines(tmp_path, monkeypatch):
    """The compare table scores each run against the ground truth; run_slam is replaced by a canned result."""
    import types

    from eval import compare as compare_module
    from odometry.base.geometry import yaw_pose
    from odometry.base.trajectory_metrics import ate

    gt = np.stack([yaw_pose(0.01 * i, [i * 1.0, np.sin(i / 5.0), 0.0]) for i in range(60)])
    odometry = gt.copy()
    odometry[:, 1, 3] += np.linspace(0, 2.0, 60)
    optimised = gt.copy()
    optimised[:, 1, 3] += np.linspace(0, 0.5, 60)
    sequence = types.SimpleNamespace(gt_poses=gt)
    result = types.SimpleNamespace(
        poses=optimised, odometry_poses=odometry, accepted_loops=[1, 2], summary={"wall_s": 3.0}
    )
    monkeypatch.setattr("odometry.datasets.open_sequence", lambda uri: sequence)
    monkeypatch.setattr("loopclosure.slam.run_slam", lambda *a, **k: result)
    monkeypatch.setenv("LOOPCLOSURE_BASELINES_VENV", str(tmp_path / "no-venv"))
    path, rows = compare_module.compare("sim:fake", tmp_path / "cmp", descriptors=("scancontext",))
    by_name = {r.name: r.figures() for r in rows}
    assert by_name["KISS-ICP odometry"]["ate_rmse_m"] == pytest.approx(ate(gt, odometry)["rmse"])
    assert by_name["ours + scancontext"]["ate_rmse_m"] == pytest.approx(ate(gt, optimised)["rmse"])
    assert by_name["ours + scancontext"]["closures"] == 2
    assert by_name["kiss-slam"]["note"].startswith("skipped:") and not (tmp_path / "cmp" / "kitti").exists()
    report = path.read_text()
    assert "ate.png" in report and "trajectories.png" in report and (tmp_path / "cmp" / "ate.png").is_file()


def test_cli_recall_pnv_matches_the_protocol(tmp_path):
    _write_usyd(tmp_path / "USyd", scans=6)
    uris = [f"usyd:{tmp_path / 'USyd'}?week={w}" for w in ("01", "02")]
    out = runner.invoke(
        app,
        ["recall", *uris, "--protocol", "pnv", "--json", str(tmp_path / "r.json"), "--plot", str(tmp_path / "r.png")],
    )
    assert out.exit_code == 0, out.output
    figures = json.loads((tmp_path / "r.json").read_text())
    assert figures["radius"] == 10.0 and len(figures["pairs"]) == 2
    assert figures["recall_at_1"] == pytest.approx(np.mean([p["recall_at_1"] for p in figures["pairs"]]))
    assert (tmp_path / "r.png").stat().st_size > 10_000
    out = runner.invoke(app, ["recall", uris[0], "--protocol", "bogus"])
    assert out.exit_code != 0


def test_cli_recall_kitti_on_a_too_short_sequence_says_why(test_data):
    out = runner.invoke(app, ["recall", f"kitti:{test_data / 'kitti'}?seq=00", "--protocol", "kitti"])
    assert out.exit_code == 2 and "database and" in " ".join(out.output.split())
