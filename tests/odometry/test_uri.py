from pathlib import Path

import pytest

from odometry.datasets import READERS, parse_uri


def test_parse_uri_scheme_path_and_options():
    uri = parse_uri("kitti:/data/kitti?seq=00&nonfinite=raise&fields=x,y,z")
    assert (uri.scheme, uri.path) == ("kitti", "/data/kitti")
    assert uri.options == {"seq": "00", "nonfinite": "raise", "fields": "x,y,z"}
    assert uri.option("missing", "d") == "d"
    assert parse_uri("ROSBAG:/a/b.bag").scheme == "rosbag"
    # A one-letter "scheme" is a Windows drive letter: the path is bare.
    assert parse_uri("C:/scans").path == "C:/scans"


@pytest.mark.parametrize(
    ("layout", "scheme"),
    [
        ("run.bag", "rosbag"),
        ("bag2/metadata.yaml", "rosbag"),
        ("kitti/sequences/", "kitti"),
        ("seq/velodyne/", "kitti"),
        ("date/velodyne_sync/", "nclt"),
        ("site/robot0/lidar/", "arvc"),
        ("week/pointclouds_with_locations_5m/", "usyd"),
        ("run/pointcloud_locations_20m.csv", "pnv"),
        ("scans/0.pcd", "folder"),
    ],
)
def test_bare_paths_are_detected(tmp_path: Path, layout: str, scheme: str):
    target = tmp_path / layout
    if layout.endswith("/"):
        target.mkdir(parents=True)
    else:
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text("")
    top = tmp_path / layout.split("/")[0]
    uri = parse_uri(f"{top}?x=1")
    assert uri.scheme == scheme and uri.path == str(top) and uri.options == {"x": "1"}
    assert scheme in READERS
