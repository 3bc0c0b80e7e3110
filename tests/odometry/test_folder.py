from pathlib import Path

import numpy as np
import pytest
from scan_writers import lzf_compress, random_cloud, write_pcd, write_ply

from odometry.base.geometry import yaw_pose
from odometry.base.pose_files import write_kitti_poses, write_tum_poses
from odometry.datasets import open_sequence
from odometry.datasets.pcd import lzf_decompress, read_pcd
from odometry.datasets.ply import read_ply


def _assert_frame_matches(frame, cloud: dict[str, np.ndarray], times: bool = True) -> None:
    expected = np.column_stack([cloud["x"], cloud["y"], cloud["z"]]).astype(np.float64)
    np.testing.assert_array_equal(frame.points, expected)
    np.testing.assert_array_equal(frame.intensity, cloud["intensity"])
    if times:
        np.testing.assert_array_equal(frame.times, cloud["t"])
    else:
        assert frame.times is None


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path: Path, data: str):
    clouds = [random_cloud(500, seed=k) for k in range(3)]
    for k, cloud in enumerate(clouds):
        write_pcd(tmp_path / f"{k:06d}.pcd", cloud, data)
    sequence = open_sequence(f"folder:{tmp_path}")
    assert len(sequence) == 3
    for frame, cloud in zip(sequence, clouds, strict=True):
        _assert_frame_matches(frame, cloud)
        np.testing.assert_array_equal(frame.ring, cloud["ring"])
    # Names are indices, not epoch stamps: the stamps follow the sensor rate.
    np.testing.assert_allclose(sequence.stamps, [0.0, 0.1, 0.2])


def test_pcd_integer_fields_and_padding(tmp_path: Path):
    """Ouster-style fields: uint16 reflectivity, uint32 nanosecond time, and a PCL "_" padding field."""
    rng = np.random.default_rng(3)
    n = 200
    header = (
        "VERSION 0.7\nFIELDS x y z _ reflectivity t\nSIZE 4 4 4 1 2 4\nTYPE F F F U U U\nCOUNT 1 1 1 3 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary\n"
    )
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "u1", 3), ("r", "<u2"), ("t", "<u4")])
    record = np.zeros(n, dtype=dtype)
    for axis in "xyz":
        record[axis] = rng.normal(size=n) * 10
    record["r"] = rng.integers(0, 65535, n)
    record["t"] = np.arange(n) * 50_000  # ns
    (tmp_path / "scan.pcd").write_bytes(header.encode() + record.tobytes())
    frame = open_sequence(f"folder:{tmp_path}")[0]
    np.testing.assert_array_equal(frame.points[:, 2], record["z"])
    np.testing.assert_array_equal(frame.intensity, record["r"].astype(np.float32))
    np.testing.assert_allclose(frame.times, np.arange(n) * 50e-6, rtol=0, atol=1e-15)


def test_lzf_decoder_against_encoder():
    rng = np.random.default_rng(1)
    blocks = [bytes(300), rng.integers(0, 256, 700, dtype=np.uint8).tobytes(), b"abcabcabc" * 100, b"xy" * 500]
    data = b"".join(blocks) * 3
    packed = lzf_compress(data)
    assert len(packed) < len(data) / 2  # back references, overlapping ones included, were used
    assert lzf_decompress(packed, len(data)) == data


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_round_trip(tmp_path: Path, fmt: str):
    clouds = [random_cloud(300, seed=k) for k in range(2)]
    for k, cloud in enumerate(clouds):
        write_ply(tmp_path / f"{k}.ply", cloud, fmt, faces=4)
    sequence = open_sequence(f"folder:{tmp_path}")
    for frame, cloud in zip(sequence, clouds, strict=True):
        _assert_frame_matches(frame, cloud)
        np.testing.assert_array_equal(frame.ring, cloud["ring"])


def test_real_binary_ply_matches_trimesh(test_data: Path):
    import trimesh

    path = test_data / "registration" / "source.ply"
    fields = read_ply(path)
    reference = trimesh.load(path, process=False)
    points = np.column_stack([fields["x"], fields["y"], fields["z"]])
    assert len(points) == 69_792
    np.testing.assert_array_equal(points, np.asarray(reference.vertices, dtype=points.dtype))
    frame = open_sequence(f"folder:{path.parent}?ext=ply")[0]
    np.testing.assert_array_equal(frame.intensity, fields["scalar_intensity"])


def test_bin_kitti_default_and_float64_columns(tmp_path: Path):
    cloud = random_cloud(400)
    kitti = tmp_path / "kitti"
    kitti.mkdir()
    np.column_stack([cloud["x"], cloud["y"], cloud["z"], cloud["intensity"]]).astype(np.float32).tofile(
        kitti / "000000.bin"
    )
    _assert_frame_matches(open_sequence(f"folder:{kitti}")[0], cloud, times=False)

    wide = tmp_path / "wide"
    wide.mkdir()
    table = np.column_stack([cloud["x"], cloud["y"], cloud["z"], cloud["ring"], cloud["intensity"], cloud["t"]])
    table.astype(np.float64).tofile(wide / "000000.bin")
    frame = open_sequence(f"folder:{wide}?dtype=float64&fields=x,y,z,_,intensity,time")[0]
    _assert_frame_matches(frame, cloud)
    assert frame.ring is None


def test_npy_plain_structured_and_npz(tmp_path: Path):
    cloud = random_cloud(250)
    plain = np.column_stack([cloud["x"], cloud["y"], cloud["z"], cloud["intensity"]])
    np.save(tmp_path / "000.npy", plain)
    structured = np.zeros(250, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("t", "f8")])
    for name in structured.dtype.names:
        structured[name] = cloud[name]
    np.save(tmp_path / "001.npy", structured)
    sequence = open_sequence(f"folder:{tmp_path}")
    _assert_frame_matches(sequence[0], cloud, times=False)
    _assert_frame_matches(sequence[1], cloud)

    npz = tmp_path / "npz"
    npz.mkdir()
    np.savez(npz / "a.npz", points=plain[:, :3], intensity=cloud["intensity"], time=cloud["t"])
    np.savez(npz / "b.npz", **{name: cloud[name] for name in ("x", "y", "z", "intensity", "t")})
    for frame in open_sequence(f"folder:{npz}"):
        _assert_frame_matches(frame, cloud)


def test_epoch_names_give_stamps_and_numeric_sort(tmp_path: Path):
    cloud = random_cloud(10)
    table = np.column_stack([cloud["x"], cloud["y"], cloud["z"]])
    stamps_us = [1326652795280148, 1326652795380151, 1326652795480099]
    for stamp in reversed(stamps_us):
        np.save(tmp_path / f"{stamp}.npy", table)
    sequence = open_sequence(f"folder:{tmp_path}")
    np.testing.assert_allclose(sequence.stamps, np.asarray(stamps_us) * 1e-6, rtol=0, atol=1e-6)


@pytest.mark.parametrize("fmt", ["kitti", "tum"])
def test_poses_file(tmp_path: Path, fmt: str):
    scans = tmp_path / "scans"
    scans.mkdir()
    cloud = random_cloud(20)
    for k in range(4):
        np.save(scans / f"{k}.npy", np.column_stack([cloud["x"], cloud["y"], cloud["z"]]))
    poses = np.stack([yaw_pose(0.1 * k + 1e-9, np.array([k * 1.5, 0.3, -0.01])) for k in range(4)])
    stamps = 100.0 + np.array([0.0, 0.1, 0.2, 0.3])
    poses_file = tmp_path / "poses.txt"
    if fmt == "kitti":
        write_kitti_poses(poses_file, poses)
    else:
        write_tum_poses(poses_file, stamps, poses)
    sequence = open_sequence(f"folder:{scans}?poses={poses_file}")
    np.testing.assert_allclose(sequence.gt_poses, poses, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(sequence[2].gt_pose, sequence.gt_poses[2])
    assert sequence.path_length() == pytest.approx(4.5)
    if fmt == "tum":
        np.testing.assert_array_equal(sequence.stamps, stamps)


def test_read_pcd_names_fields(tmp_path: Path):
    cloud = random_cloud(5)
    write_pcd(tmp_path / "a.pcd", cloud, "ascii")
    assert set(read_pcd(tmp_path / "a.pcd")) == set(cloud)


def test_kitti_raw_layout_stamps(tmp_path: Path):
    """KITTI raw: velodyne_points/data/*.bin with dates in velodyne_points/timestamps.txt."""
    data = tmp_path / "velodyne_points" / "data"
    data.mkdir(parents=True)
    for k in range(3):
        np.zeros((4, 4), np.float32).tofile(data / f"{k:010d}.bin")
    dates = ["2011-09-26 13:02:25.964389445", "2011-09-26 13:02:26.068528959", "2011-09-26 13:02:26.172630405"]
    (tmp_path / "velodyne_points" / "timestamps.txt").write_text("\n".join(dates) + "\n")
    sequence = open_sequence(f"folder:{data}")
    epoch = 1317042145.0  # 2011-09-26 13:02:25 UTC
    np.testing.assert_allclose(sequence.stamps - epoch, [0.964389445, 1.068528959, 1.172630405], rtol=0, atol=1e-6)
