"""The baseline runners against stand-in tools that write exactly the layout kiss-slam 0.0.2 and map_closures
2.2.0 wrote on a sim:town export (names, folders, number formats, progress bars), and the venv/export checks."""

import stat
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from eval.baselines import export, venv
from eval.baselines.common import BaselineUnavailable, progress_seconds
from eval.baselines.runners import TOOLS, run_baseline
from eval.compare import MethodRow, add_ratios, reference_row
from odometry.base.geometry import invert, yaw_pose

#: The tqdm lines kiss_slam_pipeline printed (\r-separated, then the local-map bar without a total).
KISS_SLAM_BARS = (
    "\r 99%|█████████▉| 299/300 [05:21<00:00,  1.31 frames/s]"
    "\r100%|██████████| 300/300 [05:22<00:00,  1.35 frames/s]"
    "\r100%|██████████| 300/300 [05:22<00:00,  1.07s/ frames]\n"
    "KissSLAM| Writing Local Maps on Disk\n\r0it [00:00, ?it/s]\r3it [00:00, 61.10it/s]\n"
)

#: A KITTI calib.txt Tr (velodyne -> cam0) with a rotation and an offset, so frame mix-ups show.
TR = np.array([[0.0, -1.0, 0.0, -0.01], [0.0, 0.0, -1.0, -0.07], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]])


def _trajectory(n: int = 30) -> np.ndarray:
    return np.stack([yaw_pose(0.03 * i, [1.2 * i, 0.1 * i, 0.0]) for i in range(n)])


def _kitti_text(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.18e}" for v in p[:3].ravel()) + "\n" for p in poses)


def _dataset(root: Path) -> Path:
    seq = root / "sequences" / "00"
    seq.mkdir(parents=True)
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, TR[:3].ravel())) + "\n")
    return root


def _fake_tool(venv_root: Path, name: str, body: str) -> None:
    """An executable ``name`` in a stamped environment that runs ``body`` (Python) with the tool's argv."""
    bin_dir = venv_root / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    script = bin_dir / name
    preamble = "import os, sys\nfrom pathlib import Path\n"
    script.write_text(f"#!{sys.executable}\n{preamble}{textwrap.dedent(body)}")
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    (venv_root / venv.STAMP).write_text("\n".join(venv.PACKAGES) + "\n")


def test_kiss_slam_layout_is_parsed(tmp_path, monkeypatch):
    poses = TR @ _trajectory() @ invert(TR)  # kiss-slam calibrates its poses into cam0
    graph = (
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1 \nFIX 0\n"
        "VERTEX_SE3:QUAT 1 100.135 0.174579 2.61992 -0.00521468 -0.0167224 0.000639069 0.999846 \n"
        + "".join(
            f"EDGE_SE3:QUAT {i} {i + 1} 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1 \n" for i in range(5)
        )
        + "EDGE_SE3:QUAT 4 0 0.5 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1 \n"
    )
    (tmp_path / "poses.txt").write_text(_kitti_text(poses))
    (tmp_path / "graph.g2o").write_text(graph)
    _fake_tool(
        tmp_path / "venv",
        "kiss_slam_pipeline",
        f"""
        assert sys.argv[1:] == [{str(tmp_path / "data")!r}, "--dataloader", "kitti", "--sequence", "00"]
        run = Path("slam_output") / "2026-12-14_19-23-48"
        (run / "local_maps" / "plys").mkdir(parents=True)
        os.symlink(run.resolve(), "slam_output/latest")
        (run / "00_poses_kitti.txt").write_text(Path({str(tmp_path / "poses.txt")!r}).read_text())
        (run / "00_gt_kitti.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\\n")
        (run / "local_maps" / "local_map_graph.g2o").write_text(Path({str(tmp_path / "graph.g2o")!r}).read_text())
        sys.stderr.write({KISS_SLAM_BARS!r})
        """,
    )
    monkeypatch.setenv("LOOPCLOSURE_BASELINES_VENV", str(tmp_path / "venv"))
    result = run_baseline("kiss-slam", tmp_path / "data", "00", tmp_path / "out", create_venv=False)
    assert result.ok, result.skipped
    np.testing.assert_allclose(result.poses, poses, atol=1e-12)
    np.testing.assert_array_equal(result.closures, [[4, 0]])
    assert result.closure_unit == "local map" and result.output_dir.name == "2026-12-14_19-23-48"
    assert result.loop_seconds == 322.0 and result.fps == pytest.approx(30 / 322.0)


@pytest.mark.parametrize("closures", [0, 2])
def test_map_closures_layout_is_parsed_and_moved_to_cam0(tmp_path, monkeypatch, closures):
    lidar = _trajectory()
    rows = [[3, 0, *yaw_pose(0.1, [0.5, 0.2, 0.0]).ravel()], [5, 1, *np.eye(4).ravel()]][:closures]
    np.savetxt(tmp_path / "poses.txt", lidar[:, :3].reshape(-1, 12))  # what its _log_to_file does
    np.savetxt(tmp_path / "closures.txt", np.asarray(rows))  # an empty file without closures
    _fake_tool(
        tmp_path / "venv",
        "map_closure_pipeline",
        f"""
        data, results = sys.argv[1:3]
        assert sys.argv[3:] == ["--dataloader", "kitti", "--sequence", "00"]
        run = Path(results) / "00_results" / "2026-12-14_19-31-02"
        run.mkdir(parents=True)
        (run / "kiss_poses_kitti.txt").write_text(Path({str(tmp_path / "poses.txt")!r}).read_text())
        (run / "map_closures.txt").write_text(Path({str(tmp_path / "closures.txt")!r}).read_text())
        (run / "database.bin").write_bytes(b"")
        sys.stderr.write("\\rProcessing Scans for Loop Closures: 100%|██████████| 30/30 [1:02:03<00:00, 1.2s/ frames]")
        """,
    )
    monkeypatch.setenv("LOOPCLOSURE_BASELINES_VENV", str(tmp_path / "venv"))
    result = run_baseline("map_closures", _dataset(tmp_path / "data"), "00", tmp_path / "out", create_venv=False)
    assert result.ok, result.skipped
    expected = np.stack([TR @ p @ np.linalg.inv(TR) for p in lidar])  # the KITTI devkit's velodyne -> cam0
    np.testing.assert_allclose(result.poses, expected, atol=1e-9)
    np.testing.assert_array_equal(result.closures, np.array([[3, 0], [5, 1]])[:closures])
    assert result.loop_seconds == 3723.0


def test_a_failing_tool_is_skipped_with_its_output_tail(tmp_path, monkeypatch):
    _fake_tool(
        tmp_path / "venv", "kiss_slam_pipeline", "print('ModuleNotFoundError: No module named PIL')\nsys.exit(1)"
    )
    monkeypatch.setenv("LOOPCLOSURE_BASELINES_VENV", str(tmp_path / "venv"))
    result = run_baseline("kiss-slam", tmp_path, "00", tmp_path / "out", create_venv=False)
    assert not result.ok and "exited with 1" in result.skipped and "PIL" in result.skipped


def test_an_environment_built_for_other_packages_is_not_used(tmp_path, monkeypatch):
    monkeypatch.setenv("LOOPCLOSURE_BASELINES_VENV", str(tmp_path / "venv"))
    _fake_tool(tmp_path / "venv", TOOLS["kiss-slam"], "pass")
    assert venv.tool(TOOLS["kiss-slam"], create=False) == tmp_path / "venv" / "bin" / TOOLS["kiss-slam"]
    (tmp_path / "venv" / venv.STAMP).write_text("kiss-slam==0.0.2\nmap_closures==2.2.0\n")  # no pillow
    with pytest.raises(BaselineUnavailable, match="other packages"):
        venv.tool(TOOLS["kiss-slam"], create=False)


def test_progress_seconds_takes_the_last_finished_bar():
    assert progress_seconds(KISS_SLAM_BARS) == 322.0
    assert progress_seconds("\r 50%|█    | 150/300 [02:00<02:00, 1.2 frames/s]") is None


def test_an_export_is_redone_for_another_uri(tmp_path, monkeypatch):
    written = []

    def fake_export(sequence, root, seq, workers=1):
        written.append(sequence)
        (root / "sequences" / seq).mkdir(parents=True)
        (root / "sequences" / seq / "times.txt").write_text("0.1\n")

    monkeypatch.setattr(export, "open_sequence", lambda uri: uri)
    monkeypatch.setattr("odometry.sim.export_kitti", fake_export)
    assert export.kitti_layout("sim:town?frames=3", tmp_path) == (tmp_path / "kitti", "00")
    export.kitti_layout("sim:town?frames=3", tmp_path)
    export.kitti_layout("sim:town?frames=4", tmp_path)
    assert written == ["sim:town?frames=3", "sim:town?frames=4"]
    assert (tmp_path / "kitti" / export.SOURCE_FILE).read_text().strip() == "sim:town?frames=4"


def test_an_export_is_redone_when_the_simulator_renders_otherwise(tmp_path, monkeypatch):
    """Same URI, another render version (the streets changed): the old scans are not reused."""
    written = []

    class Rendered:
        def __init__(self, version):
            self.render_version = version

    def fake_export(sequence, root, seq, workers=1):
        written.append(sequence.render_version)
        (root / "sequences" / seq).mkdir(parents=True)
        (root / "sequences" / seq / "times.txt").write_text("0.1\n")

    monkeypatch.setattr("odometry.sim.export_kitti", fake_export)
    for version in ("3.streets2", "3.streets2", "3.streets3"):
        monkeypatch.setattr(export, "open_sequence", lambda uri, version=version: Rendered(version))
        export.kitti_layout("sim:trajectory?poses=00.txt", tmp_path)
    assert written == ["3.streets2", "3.streets3"]


def test_ratios_divide_our_last_scored_run_by_each_row():
    rows = [MethodRow(n, None, None) for n in ("KISS-ICP odometry", "ours + scancontext", "ours + minkunext-si", "b")]
    figures = {
        "KISS-ICP odometry": {"ate_rmse_m": 2.0, "fps": 40.0},
        "ours + scancontext": {"ate_rmse_m": 0.5, "fps": 10.0},
        "ours + minkunext-si": {"fps": None, "note": "skipped"},
        "b": {"ate_rmse_m": 0.25, "fps": 5.0},
    }
    reference = reference_row(rows, figures)
    add_ratios(figures, reference)
    assert reference == "ours + scancontext"
    assert figures["b"]["ate_ratio"] == 2.0 and figures["b"]["fps_ratio"] == 2.0
    assert figures["KISS-ICP odometry"]["ate_ratio"] == 0.25 and figures["ours + minkunext-si"]["fps_ratio"] is None
