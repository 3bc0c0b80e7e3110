"""`loopclosure info URI` on a written sequence of every format, and the summary figures themselves."""

import re
import struct
from pathlib import Path

import numpy as np
import pytest
from scan_writers import random_cloud, velodyne_cloud, velodyne_pointcloud2, write_pcd
from typer.testing import CliRunner

from loopclosure.cli import app
from odometry.base.geometry import yaw_pose
from odometry.base.pose_files import write_kitti_poses
from odometry.datasets import open_sequence
from odometry.summary import summarize

RUNNER = CliRunner()


def _info(uri: str) -> dict[str, str]:
    result = RUNNER.invoke(app, ["info", uri], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    rows = {}
    for line in result.output.splitlines():
        cells = [cell.strip() for cell in re.split(r"[│|]", line) if cell.strip()]
        if len(cells) == 2:
            rows[cells[0]] = cells[1]
    return rows


def _pcd_folder(root: Path) -> tuple[str, list[dict[str, np.ndarray]]]:
    folder = root / "pcd"
    folder.mkdir()
    clouds = [random_cloud(100 + 50 * k, seed=k) for k in range(3)]
    for k, cloud in enumerate(clouds):
        write_pcd(folder / f"{k}.pcd", cloud, "binary")
    poses = np.stack([yaw_pose(0.0, np.array([3.0 * k, 4.0 * k, 0.0])) for k in range(3)])
    write_kitti_poses(root / "poses.txt", poses)
    return f"folder:{folder}?poses={root / 'poses.txt'}", clouds


def test_info_on_a_folder(tmp_path: Path):
    uri, clouds = _pcd_folder(tmp_path)
    rows = _info(uri)
    assert rows["frames"] == "3"
    assert rows["points/frame min / median / max"] == "100 / 150 / 200"
    low = min(c["intensity"].min() for c in clouds)
    high = max(c["intensity"].max() for c in clouds)
    assert rows["intensity"] == f"[{low:.4g}, {high:.4g}] (float32)"
    assert rows["per-point time"] == "yes"
    assert rows["ground truth"] == "poses"
    assert rows["path length"] == "10.0 m"
    assert rows["reader"] == "folder"
    assert _info(uri.removeprefix("folder:"))["reader"] == "folder"  # a bare path names its reader too


def test_summary_figures(tmp_path: Path):
    uri, clouds = _pcd_folder(tmp_path)
    summary = summarize(open_sequence(uri))
    assert (summary.points_min, summary.points_median, summary.points_max) == (100, 150.0, 200)
    assert summary.intensity_max == max(float(c["intensity"].max()) for c in clouds)
    assert summary.path_length_m == pytest.approx(10.0)
    assert summary.duration_s == pytest.approx(0.2)
    sampled = summarize(open_sequence(uri), max_frames=2)  # first and last frame
    assert (sampled.points_min, sampled.points_max) == (100, 200)


def _nclt(root: Path) -> str:
    date = root / "2012-01-15"
    (date / "velodyne_sync").mkdir(parents=True)
    for utime in (1326652795280148, 1326652795380148):
        records = [(20000 + k, 20000, 19000, 55 + k, k % 32) for k in range(40)]
        (date / "velodyne_sync" / f"{utime}.bin").write_bytes(b"".join(struct.pack("<HHHBB", *r) for r in records))
    rows = [f"{t},{x},0,0,0,0,0" for t, x in ((1326652795000000, 0.0), (1326652796000000, 10.0))]
    (date / "groundtruth_2012-01-15.csv").write_text("\n".join(rows) + "\n")
    return f"nclt:{date}"


def _located(root: Path, scheme: str) -> str:
    if scheme == "usyd":
        week, folder, csv_name, dtype = root / "output_week01", "pointclouds_with_locations_5m", "x.csv", np.float32
    else:
        week, folder, csv_name, dtype = root / "run", "pointcloud_20m", "pointcloud_locations_20m.csv", np.float64
    (week / folder).mkdir(parents=True)
    stamps = (1400000000000000, 1400000003000000)
    for stamp in stamps:
        np.ones((30, 4), dtype=dtype).tofile(week / folder / f"{stamp}.bin")
    lines = ["timestamp,northing,easting"] + [f"{s},{10.0 * k},0" for k, s in enumerate(stamps)]
    name = "pointcloud_locations_5m_week_01.csv" if scheme == "usyd" else csv_name
    (week / name).write_text("\n".join(lines) + "\n")
    return f"{scheme}:{week}" + ("?columns=4" if scheme == "pnv" else "")


def _arvc(root: Path) -> str:
    scans = root / "robot0" / "lidar" / "data"
    scans.mkdir(parents=True)
    for k in range(2):
        (scans / f"{1650000000 + k}.csv").write_text("x,y,z,intensity\n1,2,3,400\n4,5,6,900\n")
    return f"arvc:{root}"


def _kitti(root: Path) -> str:
    seq = root / "sequences" / "03"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(2):
        np.full((20, 4), 0.5, dtype=np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
    return f"kitti:{root}?seq=03"


def _rosbag(root: Path) -> str:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(root / "bag", version=9) as writer:
        connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=typestore)
        for k in range(2):
            msg = velodyne_pointcloud2(typestore, velodyne_cloud(k, 60), 10**18 + k * 10**8)
            writer.write(connection, 10**18 + k * 10**8, typestore.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    return f"rosbag:{root / 'bag'}"


@pytest.mark.parametrize(
    ("make", "truth", "points", "has_time"),
    [
        (_nclt, "poses", "40 / 40 / 40", "no"),
        (lambda root: _located(root, "pnv"), "positions", "30 / 30 / 30", "no"),
        (lambda root: _located(root, "usyd"), "positions", "30 / 30 / 30", "no"),
        (_arvc, "none", "2 / 2 / 2", "no"),
        (_kitti, "none", "20 / 20 / 20", "no"),
        (_rosbag, "none", "60 / 60 / 60", "yes"),
    ],
)
def test_info_on_every_format(tmp_path: Path, make, truth: str, points: str, has_time: str):
    if make is _rosbag:
        pytest.importorskip("rosbags")
    rows = _info(make(tmp_path))
    assert rows["frames"] == "2"
    assert rows["points/frame min / median / max"] == points
    assert rows["ground truth"] == truth
    assert rows["per-point time"] == has_time
    assert rows["intensity"] != "none"


def test_info_reports_bad_input_without_a_traceback(tmp_path: Path):
    result = RUNNER.invoke(app, ["info", f"nosuch:{tmp_path}"])
    assert result.exit_code == 2
    assert "unknown sequence scheme 'nosuch'" in result.output and "Traceback" not in result.output
