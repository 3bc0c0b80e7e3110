"""Oxford / PointNetVLAD, IntensityOxford and USyd: float .bin submaps named by timestamp, with a location CSV."""

from pathlib import Path

import numpy as np
import pytest

from odometry.datasets import open_sequence


def _write_run(run_dir: Path, folder: str, csv_name: str, stamps: list[int], dtype, columns: int) -> list[np.ndarray]:
    (run_dir / folder).mkdir(parents=True)
    rng = np.random.default_rng(len(stamps) + columns)
    clouds = []
    for stamp in stamps:
        cloud = rng.uniform(-1, 1, size=(4096, columns)).astype(dtype)
        cloud.tofile(run_dir / folder / f"{stamp}.bin")
        clouds.append(cloud)
    rows = ["timestamp,northing,easting"]
    rows += [f"{stamp},{5735000.5 + 20 * k!r},{620000.25 - 3 * k!r}" for k, stamp in enumerate(stamps)]
    (run_dir / csv_name).write_text("\n".join(rows) + "\n")
    return clouds


STAMPS = [1400505794134176, 1400505797121357, 1400505800156104]


def test_pnv_benchmark_run(tmp_path: Path):
    runs = tmp_path / "oxford"
    csv_name = "pointcloud_locations_20m.csv"
    clouds = _write_run(runs / "2014-05-19-13-20-57", "pointcloud_20m", csv_name, STAMPS, np.float64, 3)
    _write_run(
        runs / "2014-06-26-09-24-58", "pointcloud_20m", "pointcloud_locations_20m.csv", STAMPS[:1], np.float64, 3
    )
    for uri in (f"pnv:{runs}?run=2014-05-19-13-20-57", f"oxford:{runs}?run=0", f"pnv:{runs / '2014-05-19-13-20-57'}"):
        sequence = open_sequence(uri)
        assert len(sequence) == 3 and sequence.sensor.name == "lms151"
        for frame, cloud in zip(sequence, clouds, strict=True):
            np.testing.assert_array_equal(frame.points, cloud)
            assert frame.intensity is None
        np.testing.assert_array_equal(sequence.stamps, np.asarray(STAMPS) * 1e-6)
        np.testing.assert_array_equal(sequence.positions[:, 0], 5735000.5 + 20 * np.arange(3))
        np.testing.assert_array_equal(sequence.positions[:, 1], 620000.25 - 3 * np.arange(3))
        assert sequence.gt_poses is None
        assert sequence.path_length() == pytest.approx(2 * np.hypot(20, 3))


def test_intensity_oxford_overlap_folder(tmp_path: Path):
    run = tmp_path / "IntensityOxford" / "runs" / "2015-02-03-08-45-10"
    clouds = _write_run(
        run, "pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv", STAMPS, np.float64, 4
    )
    sequence = open_sequence(f"pnv:{tmp_path / 'IntensityOxford'}?run=2015-02-03-08-45-10")
    for frame, cloud in zip(sequence, clouds, strict=True):
        np.testing.assert_array_equal(frame.points, cloud[:, :3])
        np.testing.assert_array_equal(frame.intensity, cloud[:, 3].astype(np.float32))


def test_usyd_week(tmp_path: Path):
    week = tmp_path / "USyd" / "weeks" / "output_week07"
    stamps = [1500336009183447, 1500336012183447]
    csv_name = "pointcloud_locations_5m_week_07.csv"
    clouds = _write_run(week, "pointclouds_with_locations_5m", csv_name, stamps, np.float32, 4)
    sequence = open_sequence(f"usyd:{tmp_path / 'USyd'}?week=7")
    assert sequence.sensor.name == "vlp16" and sequence.name == "usyd-week07"
    for frame, cloud in zip(sequence, clouds, strict=True):
        np.testing.assert_array_equal(frame.points, cloud[:, :3].astype(np.float64))
        np.testing.assert_array_equal(frame.intensity, cloud[:, 3])
    np.testing.assert_allclose(sequence.positions[1], [5735020.5, 619997.25, 0.0])


def test_wrong_column_count_is_caught(tmp_path: Path):
    from odometry.base.errors import FileFormatError

    run = tmp_path / "run"
    _write_run(run, "pointcloud_20m", "pointcloud_locations_20m.csv", STAMPS[:1], np.float64, 3)
    # 4096 x 3 float64 values also divide into 3072 records of 4: the fixed submap size tells them apart.
    with pytest.raises(FileFormatError, match="holds 4096 points of 3 float64 values, not 4: use columns=3"):
        open_sequence(f"pnv:{run}?columns=4")
