"""KITTI export read back by the kitti: reader."""

import numpy as np

from odometry.base.geometry import invert
from odometry.datasets import open_sequence
from odometry.sim import export_kitti


def test_export_round_trip_through_the_kitti_reader(tmp_path, short_uri):
    sim = open_sequence(short_uri + "&frames=4")
    export_kitti(sim, tmp_path, progress=False)
    back = open_sequence(f"kitti:{tmp_path}?seq=00&sensor=vlp16")
    assert len(back) == len(sim) == 4
    np.testing.assert_allclose(back.stamps, sim.stamps, atol=1e-6)
    expected = invert(sim.gt_poses[0]) @ sim.gt_poses
    np.testing.assert_allclose(back.gt_poses, expected, atol=1e-9)
    for index in (0, 3):
        a, b = sim[index], back[index]
        np.testing.assert_allclose(b.points, a.points, atol=1e-4)
        np.testing.assert_allclose(b.intensity, a.intensity / 255.0, atol=1e-6)
    raw = np.fromfile(tmp_path / "sequences" / "00" / "velodyne" / "000000.bin", dtype=np.float32)
    assert raw.size == 4 * len(sim[0])


def test_an_export_in_two_processes_writes_the_same_files(tmp_path, short_uri):
    sim = open_sequence(short_uri + "&frames=5")
    export_kitti(sim, tmp_path / "one", progress=False)
    export_kitti(sim, tmp_path / "two", progress=False, workers=2)
    for name in ("velodyne/000000.bin", "velodyne/000004.bin", "times.txt", "calib.txt"):
        one, two = (tmp_path / p / "sequences" / "00" / name for p in ("one", "two"))
        assert one.read_bytes() == two.read_bytes(), name
    assert (tmp_path / "one/poses/00.txt").read_bytes() == (tmp_path / "two/poses/00.txt").read_bytes()
