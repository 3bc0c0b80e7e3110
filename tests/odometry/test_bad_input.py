"""Each kind of bad input gets a loopclosure.errors exception that names the file and the problem.

`BAD_FILES` is a table of malformed files, each written here by the test: reading it must raise the listed
error, whose message and ``path`` name the file at fault (and the line, frame or key where there is one).
"""

import struct
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scan_writers import (
    lzf_compress,
    npy_claiming,
    pcd_bytes,
    ply_bytes,
    random_cloud,
    write_kitti_sequence,
    write_pcd,
)

from odometry.base.errors import (
    ConfigError,
    DataError,
    EmptyScanError,
    FileFormatError,
    NonFiniteError,
    PoseMismatchError,
    StampError,
    UnknownSchemeError,
)
from odometry.base.pose_files import write_kitti_poses
from odometry.datasets import READERS, open_sequence
from odometry.frame import MAX_COORDINATE_M, FarPointsWarning, NonFinitePointsWarning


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


# ------------------------------------------------------------------------------------------ the table
@dataclass(frozen=True)
class Bad:
    """``make(root)`` writes a malformed input under ``root`` and returns (URI to read, file the error names)."""

    make: Callable[[Path], tuple[str, Path]]
    error: type[Exception]
    match: str


def _scan_file(name: str, raw: bytes | Callable[[Path], None], uri_options: str = "") -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        folder = root / "scans"
        folder.mkdir()
        path = folder / name
        raw(path) if callable(raw) else path.write_bytes(raw)
        return f"folder:{folder}{uri_options}", path

    return make


def _npz(arrays: dict[str, np.ndarray]) -> Callable[[Path], None]:
    return lambda path: np.savez(path, **arrays)


def _npz_member(name: str, raw: bytes) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr(name, raw)

    return write


def _damaged_npz(cut: bool) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        np.savez(path, points=np.arange(150.0).reshape(50, 3))
        raw = path.read_bytes()
        # Cut in half (no central directory), or one data byte flipped (the CRC catches it).
        path.write_bytes(raw[: len(raw) // 2] if cut else raw[:200] + bytes([raw[200] ^ 0xFF]) + raw[201:])

    return write


POINTS3 = np.arange(9, dtype="<f4").tobytes()  # three x, y, z float32 points
XYZ = ["property float x", "property float y", "property float z"]


def _lzf(stream: bytes, size: int = 36) -> bytes:
    return pcd_bytes(struct.pack("<II", len(stream), size) + stream, DATA="binary_compressed")


def _with_times(text: str | bytes, ext: str = "bin") -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        folder = root / "scans"
        folder.mkdir()
        for k in range(3):
            np.ones((5, 4), np.float32).tofile(folder / f"{k:06d}.bin")
        (folder / "times.txt").write_bytes(text.encode() if isinstance(text, str) else text)
        return f"folder:{folder}", folder / "times.txt"

    return make


def _named_scans(*stems: str) -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        folder = root / "scans"
        folder.mkdir()
        for stem in stems:
            np.ones((5, 4), np.float32).tofile(folder / f"{stem}.bin")
        return f"folder:{folder}", folder

    return make


def _folder_poses(text: str | bytes) -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        folder = root / "scans"
        folder.mkdir()
        for k in range(2):
            np.ones((5, 4), np.float32).tofile(folder / f"{k}.bin")
        poses = root / "poses.txt"
        poses.write_bytes(text.encode() if isinstance(text, str) else text)
        return f"folder:{folder}?poses={poses}", poses

    return make


def _kitti(times: str | bytes, calib: str | None = None) -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        seq = write_kitti_sequence(root, 3, times)
        if calib is None:
            return f"kitti:{root}?seq=0", seq / "times.txt"
        (seq / "calib.txt").write_text(calib)
        (root / "poses").mkdir()
        write_kitti_poses(root / "poses" / "00.txt", np.repeat(np.eye(4)[None], 3, axis=0))
        return f"kitti:{root}?seq=0", seq / "calib.txt"

    return make


def _kitti_folder_scan(root: Path) -> tuple[str, Path]:
    seq = write_kitti_sequence(root, 2)
    (seq / "velodyne" / "000002.bin").mkdir()
    return f"kitti:{seq}", seq / "velodyne" / "000002.bin"


def _nclt_names(*stems: str) -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        scans = root / "2012-01-08" / "velodyne_sync"
        scans.mkdir(parents=True)
        for stem in stems:
            np.full(20, 20000, dtype="<u2").tofile(scans / f"{stem}.bin")
        return f"nclt:{root / '2012-01-08'}", scans

    return make


def _arvc(gps: str | bytes | None = None, scan: str | bytes | None = None) -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        scans = root / "robot0" / "lidar" / "data"
        scans.mkdir(parents=True)
        for stem in ("1600000000000000000", "1600000000100000000"):
            (scans / f"{stem}.csv").write_text("x,y,z,intensity\n1,2,3,4\n5,6,7,8\n")
        if scan is not None:
            (scans / "1600000000000000000.csv").write_bytes(scan.encode() if isinstance(scan, str) else scan)
        gps_file = root / "robot0" / "gps" / "data.csv"
        gps_file.parent.mkdir(parents=True)
        text = gps if gps is not None else "timestamp,x,y\n1599999999000000000,1,2\n1600000001000000000,3,4\n"
        gps_file.write_bytes(text.encode() if isinstance(text, str) else text)
        return f"arvc:{root}", gps_file if gps is not None else scans / "1600000000000000000.csv"

    return make


def _pnv(csv: str | bytes) -> Callable:
    def make(root: Path) -> tuple[str, Path]:
        run = root / "run"
        (run / "pointcloud_20m").mkdir(parents=True)
        for stamp in ("1400000000000000", "1400000000100000"):
            np.zeros((4096, 3)).tofile(run / "pointcloud_20m" / f"{stamp}.bin")
        path = run / "pointcloud_locations_20m.csv"
        path.write_bytes(csv.encode() if isinstance(csv, str) else csv)
        return f"pnv:{run}", path

    return make


BINARY = bytes(range(256)) * 2  # NUL bytes and invalid UTF-8 where text belongs
LATIN1 = "0.0\n0.1 # caf\xe9\n".encode("latin-1")
PNV_HEADER = "timestamp,northing,easting\n"

BAD_FILES = {
    # PCD
    "pcd POINTS -5": Bad(_scan_file("0.pcd", pcd_bytes(POINTS3, POINTS="-5")), FileFormatError, "negative"),
    "pcd POINTS smaller than the data": Bad(
        _scan_file("0.pcd", pcd_bytes(POINTS3, WIDTH="1", POINTS="1")), FileFormatError, r"\(3 points\), 1 points need"
    ),
    "pcd POINTS larger than the data": Bad(
        _scan_file("0.pcd", pcd_bytes(POINTS3, WIDTH="5", POINTS="5")), FileFormatError, "5 points need 60"
    ),
    "pcd POINTS is not WIDTH x HEIGHT": Bad(
        _scan_file("0.pcd", pcd_bytes(POINTS3[:24], POINTS="2")), FileFormatError, "POINTS 2 is not WIDTH 3 x HEIGHT 1"
    ),
    "pcd huge WIDTH": Bad(
        _scan_file("0.pcd", pcd_bytes(POINTS3, WIDTH="100000000000", POINTS="100000000000")),
        FileFormatError,
        "100000000000 points need 1200000000000",
    ),
    "pcd COUNT 0": Bad(_scan_file("0.pcd", pcd_bytes(POINTS3, COUNT="1 1 0")), FileFormatError, "at least 1 value"),
    "pcd field named twice": Bad(
        _scan_file("0.pcd", pcd_bytes(POINTS3, FIELDS="x y x")), FileFormatError, "x more than once"
    ),
    "pcd lzf back reference without its length byte": Bad(
        _scan_file("0.pcd", _lzf(b"\x00\x01\xe0")), FileFormatError, "length past the end"
    ),
    "pcd lzf long back reference at the end": Bad(
        _scan_file("0.pcd", _lzf(b"\x00\x01\xe0\xff\x00")), FileFormatError, "decodes to 265 bytes, header says 36"
    ),
    "pcd lzf stream that expands forever": Bad(
        _scan_file("0.pcd", _lzf(b"\x00\x01" + b"\xe0\xff\x00" * 5000)), FileFormatError, "decodes to more than"
    ),
    "pcd lzf back reference before the start": Bad(
        _scan_file("0.pcd", _lzf(b"\x20\x05")), FileFormatError, "before the start"
    ),
    "pcd lzf sizes that disagree with POINTS": Bad(
        _scan_file("0.pcd", _lzf(lzf_compress(POINTS3), 40)), FileFormatError, "uncompressed size 40"
    ),
    "pcd of random bytes": Bad(_scan_file("0.pcd", BINARY), FileFormatError, "no DATA line"),
    # PLY
    "ply element vertex -3": Bad(
        _scan_file("0.ply", ply_bytes(["element vertex -3", *XYZ], POINTS3)), FileFormatError, "negative count -3"
    ),
    "ply vertex count smaller than the data": Bad(
        _scan_file("0.ply", ply_bytes(["element vertex 1", *XYZ], POINTS3)), FileFormatError, "undercounts"
    ),
    "ascii ply vertex count smaller than the lines": Bad(
        _scan_file("0.ply", ply_bytes(["element vertex 1", *XYZ], b"1 2 3\n4 5 6\n", "ascii")),
        FileFormatError,
        "1 lines after its 1 vertices",
    ),
    "ply vertex count larger than the data": Bad(
        _scan_file("0.ply", ply_bytes(["element vertex 5", *XYZ], POINTS3)), FileFormatError, "5 need 60"
    ),
    "ply property named twice": Bad(
        _scan_file("0.ply", ply_bytes(["element vertex 3", *XYZ, "property float x"], POINTS3)),
        FileFormatError,
        "property 'x' twice",
    ),
    "ply vertex without properties": Bad(
        _scan_file("0.ply", ply_bytes(["element vertex 3"], POINTS3)), FileFormatError, "no property"
    ),
    "ply element before vertex larger than the file": Bad(
        _scan_file(
            "0.ply", ply_bytes(["element junk 100000000000", "property float a", "element vertex 3", *XYZ], POINTS3)
        ),
        FileFormatError,
        "elements before vertex need",
    ),
    # npy / npz
    "npy of Python objects": Bad(
        _scan_file("0.npy", lambda p: np.save(p, np.array([[1, "a", None]], dtype=object))),
        FileFormatError,
        "Python objects",
    ),
    "npz holding an object array": Bad(
        _scan_file("0.npz", _npz({"points": np.ones((2, 3)), "meta": np.array([{"a": 1}], dtype=object)})),
        FileFormatError,
        "array 'meta': holds Python objects",
    ),
    "npz of strings": Bad(
        _scan_file("0.npz", _npz({"points": np.array([["1", "2", "3"], ["4", "5", "6"]])})), FileFormatError, "text"
    ),
    "npz field of strings": Bad(
        _scan_file("0.npz", _npz({"x": np.array(["1", "2"]), "y": np.ones(2), "z": np.ones(2)})),
        FileFormatError,
        "field 'x' holds text",
    ),
    "complex-valued npy": Bad(
        _scan_file("0.npy", lambda p: np.save(p, np.array([[1 + 2j, 2, 3]]))), FileFormatError, "complex"
    ),
    "boolean npy": Bad(_scan_file("0.npy", lambda p: np.save(p, np.ones((4, 3), bool))), FileFormatError, "true/false"),
    "npy header claiming 10^10 points": Bad(
        _scan_file("0.npy", npy_claiming((10**10, 3))), FileFormatError, r"header says shape \(10000000000, 3\)"
    ),
    "npz member header claiming 10^10 points": Bad(
        _scan_file("0.npz", _npz_member("points.npy", npy_claiming((10**10, 3)))),
        FileFormatError,
        "array 'points': header says shape",
    ),
    "npz with a flipped byte": Bad(_scan_file("0.npz", _damaged_npz(cut=False)), FileFormatError, "npz"),
    "npz cut in half": Bad(_scan_file("0.npz", _damaged_npz(cut=True)), FileFormatError, "npz"),
    "npz giving x twice": Bad(
        _scan_file("0.npz", _npz({"points": np.ones((4, 3)), "x": np.zeros(4)})), FileFormatError, "both give"
    ),
    "npz with a 2-D intensity": Bad(
        _scan_file("0.npz", _npz({"points": np.ones((4, 3)), "intensity": np.ones((4, 2))})),
        DataError,
        r"intensity has shape \(4, 2\)",
    ),
    # stamps and poses of the folder reader
    "times.txt with equal stamps": Bad(_with_times("0\n1\n1\n"), StampError, "line 3: stamp 1.0 equals"),
    "times.txt with decreasing stamps": Bad(_with_times("2\n# comment\n1\n0\n"), StampError, "line 3: .* earlier"),
    "times.txt with NaN": Bad(_with_times("0\nnan\n2\n"), StampError, "line 2: stamp nan is not a finite"),
    "times.txt with a word": Bad(_with_times("0\n1\nabc\n"), FileFormatError, "line 3: 'abc' is not a stamp"),
    "times.txt of binary data": Bad(_with_times(BINARY), FileFormatError, "binary, not text"),
    "times.txt in latin-1": Bad(_with_times(LATIN1), FileFormatError, "not UTF-8 text .* line 2"),
    "name stamps that go back (s then us)": Bad(
        _named_scans("1400000000", "1300000000000000"), StampError, r"frame 1 \(1300000000000000.bin\)"
    ),
    "TUM poses going back": Bad(
        _folder_poses("1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n"), StampError, "line 2: stamp 0.0 is earlier"
    ),
    "TUM pose with a zero quaternion": Bad(
        _folder_poses("0 0 0 0 0 0 0 0\n1 0 0 0 0 0 0 1\n"), FileFormatError, "norm 0"
    ),
    "KITTI pose that is not a rotation": Bad(
        _folder_poses("2 0 0 0 0 2 0 0 0 0 2 0\n1 0 0 0 0 1 0 0 0 0 1 0\n"), FileFormatError, "pose 1 .* rotation"
    ),
    "poses file of binary data": Bad(_folder_poses(BINARY), FileFormatError, "binary, not text"),
    # KITTI
    "kitti times.txt with equal stamps": Bad(_kitti("0.0\n0.1\n0.1\n"), StampError, "line 3"),
    "kitti times.txt going back": Bad(_kitti("0.2\n0.1\n0.0\n"), StampError, "line 2"),
    "kitti times.txt with a word": Bad(_kitti("0.0\nabc\n0.2\n"), FileFormatError, "line 2"),
    "kitti times.txt of two columns": Bad(_kitti("0.0 1\n0.1 2\n0.2 3\n"), FileFormatError, "line 1"),
    "kitti times.txt of binary data": Bad(_kitti(BINARY), FileFormatError, "binary, not text"),
    "kitti scan that is a folder": Bad(_kitti_folder_scan, DataError, "is a folder, not a file"),
    "kitti calib.txt with a word": Bad(
        _kitti("0\n1\n2\n", "P0: 1\nTr: 1 0 0 0 0 1 0 0 0 0 1 x\n"), FileFormatError, "line 2: Tr holds a value"
    ),
    "kitti calib.txt of binary data": Bad(_kitti("0\n1\n2\n", BINARY.decode("latin-1")), FileFormatError, "binary"),
    # NCLT, ARVC, PointNetVLAD
    "nclt scans with the same utime": Bad(
        _nclt_names("1326000000000000", "01326000000000000"), StampError, "frame 1 .* equals"
    ),
    "arvc GPS stamp that is a word": Bad(
        _arvc("timestamp,x,y\nabc,1,2\n1600000000200000000,1,2\n"), FileFormatError, "line 2: stamp 'abc'"
    ),
    "arvc GPS of binary data": Bad(_arvc(BINARY), FileFormatError, "binary, not text"),
    "arvc GPS without a finite fix": Bad(
        _arvc("timestamp,x,y\nnan,1,2\n1600000000,nan,2\n"), FileFormatError, "no fix"
    ),
    "arvc GPS latitude out of range": Bad(
        _arvc("timestamp,latitude,longitude\n1599999999,38.2,-0.6\n1600000001,138.2,-0.6\n"),
        FileFormatError,
        "line 3: latitude 138.2",
    ),
    "arvc scan CSV of binary data": Bad(_arvc(scan=BINARY), FileFormatError, "not UTF-8|binary"),
    "arvc scan CSV naming a column twice": Bad(_arvc(scan="x,y,z,x\n1,2,3,4\n"), FileFormatError, "column twice"),
    "pnv CSV going back": Bad(
        _pnv(PNV_HEADER + "1400000000100000,1,2\n1400000000000000,1,2\n"), StampError, "line 3: .* earlier"
    ),
    "pnv CSV listing a scan twice": Bad(
        _pnv(PNV_HEADER + "1400000000000000,1,2\n1400000000000000,1,2\n"), StampError, "line 3: .* equals"
    ),
    "pnv CSV with a NaN position": Bad(
        _pnv(PNV_HEADER + "1400000000000000,nan,2\n1400000000100000,1,2\n"), FileFormatError, "line 2: the position"
    ),
    "pnv CSV of binary data": Bad(_pnv(BINARY), FileFormatError, "binary, not text"),
}


def _read_everything(uri: str) -> None:
    sequence = open_sequence(uri)
    sequence.stamps  # noqa: B018 - reading them is the check
    for index in range(len(sequence)):
        sequence[index]


@pytest.mark.parametrize("case", BAD_FILES.values(), ids=BAD_FILES.keys())
def test_bad_file_is_a_clear_error_naming_it(tmp_path: Path, case: Bad):
    uri, path = case.make(tmp_path)
    with pytest.raises(case.error, match=case.match) as info:
        _read_everything(uri)
    assert info.value.path == str(path) and str(info.value).count(str(path)) == 1  # named once: not re-wrapped


def _usyd_week(root: Path) -> Path:
    week = root / "output_week01"
    (week / "pointclouds_with_locations_5m").mkdir(parents=True)
    np.zeros((10, 4), np.float32).tofile(week / "pointclouds_with_locations_5m" / "1500000000.bin")
    (week / "pointcloud_locations_5m_week_01.csv").write_text(PNV_HEADER + "1500000000,1,2\n")
    return week


def _sample_uri(scheme: str, root: Path) -> str:
    """A readable recording of each reader but bags (the simulator needs none)."""
    layouts = {
        "kitti": lambda: write_kitti_sequence(root, 2),
        "folder": lambda: _named_scans("0")(root)[1],
        "nclt": lambda: _nclt_names("1326000000000000")(root)[1].parent,
        "arvc": lambda: _arvc()(root)[0].removeprefix("arvc:"),
        "pnv": lambda: _pnv(PNV_HEADER + "1400000000000000,1,2\n")(root)[0].removeprefix("pnv:"),
    }
    layouts |= {"oxford": layouts["pnv"], "usyd": lambda: _usyd_week(root)}
    if scheme == "sim":
        return "sim:town?frames=1"
    return f"{scheme}:{layouts[scheme]()}"


@pytest.mark.parametrize("scheme", sorted(set(READERS) - {"rosbag"}))  # bags: test_rosbag.py
def test_unknown_and_repeated_options_are_refused(tmp_path: Path, scheme: str):
    uri = _sample_uri(scheme, tmp_path)
    join = "&" if "?" in uri else "?"
    open_sequence(uri)  # the recording itself is fine
    with pytest.raises(ConfigError, match=r"sensr \(did you mean sensor\?\)"):
        open_sequence(f"{uri}{join}sensr=vlp16")
    with pytest.raises(ConfigError, match="sensor given more than once"):
        open_sequence(f"{uri}{join}sensor=vlp16&sensor=hdl64")


@pytest.mark.parametrize("scheme", sorted(READERS))
def test_every_option_a_reader_takes_is_documented(scheme: str):
    import importlib

    module = importlib.import_module(READERS[scheme].partition(":")[0])
    documented = (module.__doc__ or "") + (importlib.import_module("odometry.datasets").__doc__ or "")
    if scheme == "sim":
        documented += importlib.import_module("odometry.sim.scenarios").__doc__ or ""
    missing = [key for key in module.OPTIONS if f"{key}=" not in documented and f"``{key}``" not in documented]
    assert not missing, f"{scheme}: options {missing} are not in the reader's docstring"


def test_points_beyond_any_lidar_range_are_dropped_with_a_count(tmp_path: Path):
    folder = _folder(tmp_path)
    table = np.array([[1.0, 2, 3], [2e5, 0, 0], [0, -1e30, 0], [4, 5, 6]])
    np.save(folder / "0.npy", table)
    with pytest.warns(FarPointsWarning, match=r"0.npy frame 0: dropped 2 of 4 points farther than 100000 m"):
        frame = open_sequence(f"folder:{folder}")[0]
    np.testing.assert_array_equal(frame.points, table[[0, 3]])
    np.save(folder / "0.npy", np.full((3, 3), 2 * MAX_COORDINATE_M))
    with pytest.warns(FarPointsWarning), pytest.raises(EmptyScanError, match="every point lies farther"):
        open_sequence(f"folder:{folder}")[0]
