"""A stopped `loopclosure slam` keeps its work: real CLI processes on a folder of scans, stopped with SIGTERM or
killed with SIGKILL mid-run. Outputs whole and parseable, summary.json saying the run did not finish, the
flushed poses there, no child process left, and no temporary file after the next run in the folder."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _processes import wait_until_gone
from _street import write_street
from typer.testing import CliRunner

from loopclosure.closer import LoopCloser
from loopclosure.slam import SlamConfig
from loopclosure.slam.outputs import LOOP_COLUMNS
from odometry.base.pose_files import read_kitti_poses, read_tum_poses

pytestmark = [
    pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals"),
    pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the child processes in /proc"),
]

ROOT = Path(__file__).resolve().parents[2]
FRAMES = 4000  # far more than a test waits for: the runs are stopped long before their end
# The CLI in a process of its own (the kernel's parent-death tie; tests/odometry/base/test_processes.py kills
# process trees tied by the pipe alone).
CLI = "from loopclosure.cli import app; app(prog_name='loopclosure')"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two runs started together (their imports overlap): one to stop with SIGTERM, one to kill."""
    base = tmp_path_factory.mktemp("stopped")
    scans = write_street(base, FRAMES)
    config = base / "run.yaml"
    # Flushed often; a read-ahead worker, so that the run has a grandchild process as well as the odometry one.
    config.write_text(
        SlamConfig.model_validate({"read_workers": 1, "output": {"flush_every_s": 0.2, "plot": False}}).to_yaml()
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    started = {}
    for name in ("sigterm", "sigkill"):
        out = base / name
        command = [sys.executable, "-c", CLI, "slam", f"folder:{scans}", "--out", str(out), "--config", str(config)]
        log = open(base / f"{name}.log", "w")  # noqa: SIM115 (closed with the process below)
        started[name] = (subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), out, log)
    yield scans, started
    for process, _, log in started.values():
        if process.poll() is None:
            process.kill()
        process.wait()
        log.close()


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children, grandchildren...), from the parent field of /proc/*/stat."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        below = [child for child, parent in parents.items() if parent in frontier]
        found += below
        frontier = below
    return found


def flushed_summary(process, out: Path, frames: int = 10, timeout_s: float = 180.0) -> dict:
    """summary.json once a flush holds at least ``frames`` frames (the run still going)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert process.poll() is None, f"the run ended early ({process.returncode}): see the log beside {out}"
        try:
            summary = json.loads((out / "summary.json").read_text())
            if summary["frames"] >= frames:
                return summary
        except FileNotFoundError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"no flush with {frames} frames in {timeout_s} s")


def check_records(out: Path) -> dict:
    """The files a flush writes are whole and agree; the summary never counts more frames than they hold."""
    summary = json.loads((out / "summary.json").read_text())
    frames = summary["frames"]
    poses = read_kitti_poses(out / "poses_kitti.txt")
    stamps, tum = read_tum_poses(out / "poses_tum.txt")
    odometry = read_kitti_poses(out / "odometry_poses_kitti.txt")
    assert len(poses) >= frames and len(tum) == len(poses) == len(odometry) and np.all(np.diff(stamps) > 0)
    assert np.all(np.isfinite(poses))
    assert (out / "loops.csv").read_text().splitlines()[0] == ",".join(LOOP_COLUMNS)
    assert (out / "graph.g2o").read_text().count("VERTEX_SE3:QUAT") >= summary["keyframes"]
    SlamConfig.from_yaml(out / "config.yaml")
    assert not list(out.glob(".*.tmp"))
    return summary


def test_sigterm_stops_the_run_with_whole_outputs_and_no_child_left(runs):
    _, started = runs
    process, out, _ = started["sigterm"]
    flushed = flushed_summary(process, out)
    assert flushed["finished"] is False and flushed["stopped_by"] is None
    children = descendants(process.pid)
    assert len(children) >= 2  # the odometry process and the read-ahead worker
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 128 + signal.SIGTERM
    assert wait_until_gone(children) == []
    summary = check_records(out)
    assert summary["finished"] is False and summary["stopped_by"] == "SIGTERM"
    assert flushed["frames"] <= summary["frames"] < FRAMES
    assert len(read_kitti_poses(out / "poses_kitti.txt")) == summary["frames"]
    # After a stop the map files are written too, whole.
    closer = LoopCloser.load(out / "map.lcmap")
    assert len(closer.keyframes) == summary["keyframes"] > 0
    assert (out / "map.ply").read_bytes().startswith(b"ply\n")
    log = (out.parent / "sigterm.log").read_text()
    assert "stopped by SIGTERM" in log and "Traceback" not in log


def test_sigkill_keeps_the_last_flush_and_leaves_no_orphan(runs):
    scans, started = runs
    process, out, _ = started["sigkill"]
    flushed = flushed_summary(process, out)
    children = descendants(process.pid)
    assert len(children) >= 2
    process.kill()
    process.wait(timeout=30)
    assert wait_until_gone(children) == [], "children outlived a killed parent"
    summary = check_records(out)
    assert summary["finished"] is False and summary["stopped_by"] is None  # killed outright: nothing said it
    assert summary["frames"] >= flushed["frames"]

    # The next run in that folder: a temporary file a kill inside a write would leave is cleared, and the
    # killed run's outputs are never mixed with the new ones.
    (out / ".poses_kitti.txt.k1ll3d.tmp").write_text("half a file")
    from loopclosure.cli import app

    runner = CliRunner()
    args = ["slam", f"folder:{scans}", "--out", str(out), "--max-frames", "12", "--config", str(out / "config.yaml")]
    refused = runner.invoke(app, args)
    assert refused.exit_code == 2 and "outputs of an earlier run" in " ".join(refused.output.split())
    assert len(read_kitti_poses(out / "poses_kitti.txt")) >= flushed["frames"]  # refusing deleted nothing
    again = runner.invoke(app, [*args, "--overwrite"])
    assert again.exit_code == 0, again.output
    summary = check_records(out)
    assert summary["finished"] is True and summary["frames"] == 12
    assert len(read_kitti_poses(out / "poses_kitti.txt")) == 12 and (out / "map.lcmap").is_file()
