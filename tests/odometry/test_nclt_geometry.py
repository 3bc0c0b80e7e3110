"""NCLT's upside-down HDL-32E on the real shared scan: every laser's beam starts at the reader's origin at its
data-sheet angle, and the ``nclt_hdl32`` profile's spherical coordinates cover what the scan holds."""

from pathlib import Path

import numpy as np
import pytest

from loopclosure.preprocess import to_spherical
from odometry.base.sensors import get_sensor
from odometry.datasets import open_sequence
from odometry.datasets.nclt import file_frame

#: The HDL-32E data sheet: 32 lasers 1.33 deg apart, +10.67 down to -30.67 deg about the sensor's own up axis.
DATA_SHEET_DEG = np.linspace(10.67, -30.67, 32)


@pytest.fixture(scope="module")
def scan(test_data: Path):
    sequence = open_sequence(f"nclt:{test_data / 'nclt' / '2012-01-15'}")
    return sequence.sensor, sequence[0]


def _cone_fits(points: np.ndarray, laser: np.ndarray) -> np.ndarray:
    """Per laser, the least-squares (angle deg, offset m) of z = tan(angle) * hypot(x, y) + offset."""
    fits = []
    for k in range(32):
        mine = points[laser == k]
        radius = np.hypot(mine[:, 0], mine[:, 1])
        (slope, offset), *_ = np.linalg.lstsq(np.column_stack([radius, np.ones_like(radius)]), mine[:, 2], rcond=None)
        fits.append((np.degrees(np.arctan(slope)), offset))
    return np.asarray(fits)


def test_every_laser_starts_at_the_origin_at_its_data_sheet_angle_seen_upside_down(scan):
    sensor, frame = scan
    assert sensor.name == "nclt_hdl32"
    fits = _cone_fits(frame.points, frame.ring)
    np.testing.assert_allclose(fits[:, 1], 0.0, atol=0.005)  # the beams start at the origin
    # Upside down in a z-up frame, each laser's elevation is minus its data-sheet angle.
    np.testing.assert_allclose(np.sort(fits[:, 0]), np.sort(-DATA_SHEET_DEG), atol=0.03)
    np.testing.assert_allclose(np.sort(fits[:, 0])[::-1], sensor.vertical_angles_deg(), atol=0.03)
    # Point by point too: the elevation about the origin, not only the fitted cone.
    elevation = np.degrees(np.arctan2(frame.points[:, 2], np.hypot(frame.points[:, 0], frame.points[:, 1])))
    nearest = np.abs(elevation[:, None] - sensor.vertical_angles_deg()[None]).min(axis=1)
    assert np.percentile(nearest, 99) < 0.2  # 5 mm quantisation of the file at a few metres


def test_the_file_frame_shows_the_data_sheet_angles_about_its_offset_centre(scan):
    _, frame = scan
    fits = _cone_fits(file_frame(frame.points), frame.ring)
    np.testing.assert_allclose(np.sort(fits[:, 0]), np.sort(DATA_SHEET_DEG), atol=0.03)
    np.testing.assert_allclose(fits[:, 1], -1.03, atol=0.005)  # the measurement of the raw file


def test_phi_after_the_offset_lands_in_the_profiles_field_of_view(scan):
    sensor, frame = scan
    phi = to_spherical(frame.points, sensor.phi_offset_deg)[:, 2]
    field = sensor.vertical_fov_deg
    assert field == pytest.approx(41.34)
    # The top beam (phi 0, at the sky: 17 returns here) and the bottom one (phi = field) bound the scan.
    assert -0.3 < phi.min() < 0.3 and field - 0.3 < phi.max() < field + 0.3
    assert np.percentile(phi, 0.5) > 0.0 and np.percentile(phi, 99.5) < field + 0.1
    # The upright HDL-32E profile would put the scan at -20..21.3 deg: half its field outside [0, 41.34].
    hdl32 = to_spherical(frame.points, get_sensor("hdl32").phi_offset_deg)[:, 2]
    assert hdl32.min() == pytest.approx(-20.0, abs=0.1) and hdl32.max() == pytest.approx(21.34, abs=0.1)


def test_the_nclt_alias_names_the_upside_down_profile():
    assert get_sensor("nclt").name == "nclt_hdl32"
    assert get_sensor("nclt_hdl32").phi_offset_deg == pytest.approx(90.0 - 30.67)
