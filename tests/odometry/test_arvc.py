from pathlib import Path

import numpy as np
import pytest

from odometry.base.errors import EmptyScanError
from odometry.datasets import open_sequence
from odometry.datasets.arvc import EARTH_RADIUS_M

T0 = 1_650_000_000.0


def _write_scans(root: Path, count: int, header: str | None = "x,y,z,intensity") -> list[np.ndarray]:
    scan_dir = root / "robot0" / "lidar" / "data"
    scan_dir.mkdir(parents=True)
    rng = np.random.default_rng(4)
    tables = []
    for k in range(count):
        table = np.column_stack([rng.normal(size=(300, 3)) * 20, rng.integers(0, 65535, 300)])
        lines = [] if header is None else [header]
        lines += [f"{float(x)!r},{float(y)!r},{float(z)!r},{int(i)}" for x, y, z, i in table]
        stamp_ns = int(round((T0 + 0.1 * k) * 1e9))
        (scan_dir / f"{stamp_ns}.csv").write_text("\n".join(lines) + "\n")
        tables.append(table)
    return tables


def test_scans_and_metric_gps(tmp_path: Path):
    tables = _write_scans(tmp_path, 4)
    gps = tmp_path / "robot0" / "gps"
    gps.mkdir()
    # Fixes at 1 Hz from T0 - 0.05 s to T0 + 0.25 s: scan 3 (T0 + 0.3) lies past the end.
    rows = ["timestamp,easting,northing,altitude"]
    rows += [f"{T0 - 0.05 + 0.1 * k!r},{700000.0 + 10 * k},{4200000.0 - 2 * k},{80.0 + k}" for k in range(4)]
    (gps / "data.csv").write_text("\n".join(rows) + "\n")

    sequence = open_sequence(f"arvc:{tmp_path}")
    assert len(sequence) == 3 and sequence.sensor.name == "os1_128"
    np.testing.assert_allclose(sequence.stamps, T0 + 0.1 * np.arange(3), rtol=0, atol=1e-6)
    # Each scan stamp is half-way between two fixes.
    expected = [[700005.0 + 10 * k, 4199999.0 - 2 * k, 80.5 + k] for k in range(3)]
    np.testing.assert_allclose(sequence.positions, expected, atol=1e-5)
    for frame, table in zip(sequence, tables, strict=False):
        np.testing.assert_array_equal(frame.points, table[:, :3])
        np.testing.assert_array_equal(frame.intensity, table[:, 3].astype(np.float32))
    assert sequence.path_length() == pytest.approx(2 * np.sqrt(10**2 + 2**2 + 1), rel=1e-6)

    kept = open_sequence(f"arvc:{tmp_path}?outside=keep")
    assert len(kept) == 4 and kept.positions is None


def test_latlon_gps_and_column_mapping(tmp_path: Path):
    """Headerless scans with the columns in another order, and a GPS file in degrees elsewhere."""
    scan_dir = tmp_path / "lidar"
    scan_dir.mkdir()
    rng = np.random.default_rng(5)
    table = np.column_stack([rng.integers(0, 4095, 50), rng.normal(size=(50, 3)), np.linspace(0, 0.1, 50)])
    for k in range(2):
        (scan_dir / f"{T0 + k:.3f}.csv").write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in table))
    lat0, lon0 = 38.27, -0.69
    fix = tmp_path / "fix.csv"
    fix.write_text(f"time,lat,lon\n{T0!r},{lat0!r},{lon0!r}\n{T0 + 1!r},{lat0 + 1e-4!r},{lon0 + 2e-4!r}\n")
    uri = f"arvc:{tmp_path}?scans=lidar&gps={fix}&fields=intensity,x,y,z,time"
    sequence = open_sequence(uri)
    frame = sequence[1]
    np.testing.assert_array_equal(frame.points, table[:, 1:4])
    np.testing.assert_array_equal(frame.intensity, table[:, 0].astype(np.float32))
    np.testing.assert_array_equal(frame.times, table[:, 4])
    east = np.radians(2e-4) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    north = np.radians(1e-4) * EARTH_RADIUS_M
    np.testing.assert_allclose(sequence.positions, [[0, 0, 0], [east, north, 0]], atol=1e-6)
    # An independent check of the projection: the haversine distance of the two fixes.
    a = (
        np.sin(np.radians(1e-4) / 2) ** 2
        + np.cos(np.radians(lat0)) * np.cos(np.radians(lat0 + 1e-4)) * np.sin(np.radians(2e-4) / 2) ** 2
    )
    assert sequence.path_length() == pytest.approx(2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(a)), abs=1e-3)


def test_header_only_scan_is_empty(tmp_path: Path):
    scan_dir = tmp_path / "robot0" / "lidar" / "data"
    scan_dir.mkdir(parents=True)
    (scan_dir / "1650000000.csv").write_text("x,y,z,intensity\n")
    sequence = open_sequence(f"arvc:{tmp_path}")
    with pytest.raises(EmptyScanError, match="1650000000.csv"):
        sequence[0]
