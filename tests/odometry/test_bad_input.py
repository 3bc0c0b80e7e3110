"""Each kind of bad input gets a loopclosure.errors exception that names the file and the problem."""

import warnings
from pathlib import Path

import numpy as np
import pytest
from scan_writers import random_cloud, write_pcd

from loopclosure.errors import (
    ConfigError,
    DataError,
    EmptyScanError,
    FileFormatError,
    NonFiniteError,
    PoseMismatchError,
    UnknownSchemeError,
)
from loopclosure.geometry import write_kitti_poses
from odometry.datasets import open_sequence
from odometry.frame import NonFinitePointsWarning


def _folder(tmp_path: Path, name: str = "scans") -> Path:
    folder = tmp_path / name
    folder.mkdir()
    return folder


@pytest.mark.parametrize(
    ("uri_of", "relative", "size"),
    [
        (lambda root: f"folder:{root}", "000000.bin", 16 * 3 + 5),  # float32 x4 records
        (lambda root: f"folder:{root}?dtype=float64&fields=x,y,z", "000000.bin", 24 * 2 + 8),
        (lambda root: f"kitti:{root}", "velodyne/000000.bin", 34),
        (lambda root: f"nclt:{root}", "velodyne_sync/1326652795280148.bin", 8 * 4 + 3),
    ],
)
def test_bin_size_not_a_multiple_of_the_record(tmp_path: Path, uri_of, relative: str, size: int):
    path = tmp_path / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bytes(size))
    sequence = open_sequence(uri_of(tmp_path))
    with pytest.raises(FileFormatError, match="not a multiple") as info:
        sequence[0]
    assert info.value.path == str(path) and path.name in str(info.value)


@pytest.mark.parametrize(("type_", "size"), [("F", 2), ("X", 4), ("U", 3)])
def test_pcd_unsupported_field_type(tmp_path: Path, type_: str, size: int):
    folder = _folder(tmp_path)
    path = folder / "scan.pcd"
    header = f"VERSION 0.7\nFIELDS x y z curvature\nSIZE 4 4 4 {size}\nTYPE F F F {type_}\nCOUNT 1 1 1 1\n"
    path.write_bytes((header + "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n").encode() + bytes(12 + size))
    with pytest.raises(FileFormatError, match=f"field 'curvature' has unsupported TYPE {type_} SIZE {size}") as info:
        open_sequence(f"folder:{folder}")[0]
    assert info.value.path == str(path)


def test_truncated_binary_pcd(tmp_path: Path):
    folder = _folder(tmp_path)
    write_pcd(folder / "a.pcd", random_cloud(100), "binary")
    raw = (folder / "a.pcd").read_bytes()
    (folder / "a.pcd").write_bytes(raw[:-10])
    with pytest.raises(FileFormatError, match="100 points need"):
        open_sequence(f"folder:{folder}")[0]


def _nonfinite_scan(folder: Path) -> np.ndarray:
    table = np.arange(40, dtype=np.float32).reshape(10, 4)
    table[2, 0] = np.nan
    table[5, 2] = np.inf
    table[7, 1] = -np.inf
    table[8, 3] = np.nan  # a NaN intensity makes the point unusable too
    table.tofile(folder / "000000.bin")
    return table


def test_nonfinite_points_dropped_with_a_count(tmp_path: Path):
    folder = _folder(tmp_path)
    table = _nonfinite_scan(folder)
    with pytest.warns(NonFinitePointsWarning, match="dropped 4 of 10 NaN/inf points") as record:
        frame = open_sequence(f"folder:{folder}")[0]
    assert "000000.bin" in str(record[0].message)
    keep = [0, 1, 3, 4, 6, 9]
    np.testing.assert_array_equal(frame.points, table[keep, :3])
    np.testing.assert_array_equal(frame.intensity, table[keep, 3])


def test_nonfinite_points_rejected_by_policy(tmp_path: Path):
    folder = _folder(tmp_path)
    _nonfinite_scan(folder)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(NonFiniteError, match="4 of 10 points are NaN or infinite") as info:
            open_sequence(f"folder:{folder}?nonfinite=raise")[0]
    assert info.value.path == str(folder / "000000.bin") and info.value.frame == 0
    with pytest.raises(ConfigError, match="nonfinite='keep'"):
        open_sequence(f"folder:{folder}?nonfinite=keep")


def test_empty_scans(tmp_path: Path):
    folder = _folder(tmp_path)
    (folder / "000000.bin").write_bytes(b"")
    np.full((3, 4), np.nan, dtype=np.float32).tofile(folder / "000001.bin")
    sequence = open_sequence(f"folder:{folder}")
    with pytest.raises(EmptyScanError, match="no point") as info:
        sequence[0]
    assert info.value.path == str(folder / "000000.bin")
    with pytest.warns(NonFinitePointsWarning), pytest.raises(EmptyScanError, match="no finite point"):
        sequence[1]
    pcd = _folder(tmp_path, "pcd")
    write_pcd(pcd / "0.pcd", {name: values[:0] for name, values in random_cloud(1).items()}, "ascii")
    with pytest.raises(EmptyScanError):
        open_sequence(f"folder:{pcd}")[0]


def test_more_poses_than_scans(tmp_path: Path):
    folder = _folder(tmp_path)
    for k in range(3):
        np.zeros((5, 4), np.float32).tofile(folder / f"{k:06d}.bin")
    poses = tmp_path / "poses.txt"
    write_kitti_poses(poses, np.repeat(np.eye(4)[None], 4, axis=0))
    with pytest.raises(PoseMismatchError, match="4 poses for 3 scans") as info:
        open_sequence(f"folder:{folder}?poses={poses}")
    assert info.value.path == str(poses)

    kitti = tmp_path / "kitti" / "sequences" / "07"
    (kitti / "velodyne").mkdir(parents=True)
    (kitti / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    np.zeros((5, 4), np.float32).tofile(kitti / "velodyne" / "000000.bin")
    (tmp_path / "kitti" / "poses").mkdir()
    write_kitti_poses(tmp_path / "kitti" / "poses" / "07.txt", np.repeat(np.eye(4)[None], 2, axis=0))
    with pytest.raises(PoseMismatchError, match="2 poses for 1 scans"):
        open_sequence(f"kitti:{tmp_path / 'kitti'}?seq=7")


def test_unknown_scheme():
    with pytest.raises(UnknownSchemeError, match="unknown sequence scheme 'velodyne'.*known schemes: .*kitti"):
        open_sequence("velodyne:/data/run1")


def test_missing_files(tmp_path: Path):
    with pytest.raises(DataError, match="scan folder does not exist") as info:
        open_sequence(f"folder:{tmp_path / 'nowhere'}")
    assert info.value.path == str(tmp_path / "nowhere")
    with pytest.raises(DataError, match="no velodyne/"):
        open_sequence(f"kitti:{tmp_path}")

    folder = _folder(tmp_path)
    for k in range(2):
        np.zeros((5, 4), np.float32).tofile(folder / f"{k}.bin")
    sequence = open_sequence(f"folder:{folder}")
    (folder / "1.bin").unlink()  # vanished after opening
    with pytest.raises(DataError, match="scan file does not exist") as info:
        sequence[1]
    assert info.value.path == str(folder / "1.bin")
    with pytest.raises(FileFormatError, match="trajectory file does not exist"):
        open_sequence(f"folder:{folder}?poses={tmp_path / 'missing.txt'}")

    date = tmp_path / "2012-01-08"
    (date / "velodyne_sync").mkdir(parents=True)
    np.zeros(3, dtype="u8").tofile(date / "velodyne_sync" / "1326000000000000.bin")
    with pytest.raises(DataError, match="ground-truth file does not exist"):
        open_sequence(f"nclt:{date}?gt={tmp_path / 'gt.csv'}")


def test_location_csv_without_the_columns(tmp_path: Path):
    run = tmp_path / "run"
    (run / "pointcloud_20m").mkdir(parents=True)
    np.zeros((4, 3)).tofile(run / "pointcloud_20m" / "1400000000000000.bin")
    (run / "pointcloud_locations_20m.csv").write_text("timestamp,x,y\n1400000000000000,1,2\n")
    with pytest.raises(FileFormatError, match="no column 'northing'") as info:
        open_sequence(f"pnv:{run}")
    assert info.value.path == str(run / "pointcloud_locations_20m.csv")
    (run / "pointcloud_locations_20m.csv").write_text("timestamp,northing,easting\n1400000000000001,1,2\n")
    with pytest.raises(DataError, match="scan of CSV timestamp 1400000000000001 is missing"):
        open_sequence(f"pnv:{run}")
