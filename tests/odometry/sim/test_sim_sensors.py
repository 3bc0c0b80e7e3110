"""Beam layouts, points per sweep and range limits of the simulated sensors."""

import numpy as np
import pytest

from odometry.base.errors import ConfigError
from odometry.base.sensors import get_sensor
from odometry.datasets.kitti import KITTI_VERTICAL_CORRECTION_DEG, correct_kitti_scan
from odometry.sim.materials import Material
from odometry.sim.raycast import WorldScene, render_sweep
from odometry.sim.sensors import SIM_SENSORS, make_sim_sensor
from odometry.sim.world import MeshBuilder, boxes

#: (beams, top deg, bottom deg, columns) from the data sheets.
SPEC = {
    "vlp16": (16, 15.0, -15.0, 1800),
    "hdl32": (32, 10.67, -30.67, 1800),
    "hdl64": (64, 2.0, -24.8, 2048),
    "os1_128": (128, 22.5, -22.5, 1024),
}


@pytest.mark.parametrize("name", SIM_SENSORS)
def test_beam_layout_matches_data_sheet(name):
    beams, top, bottom, columns = SPEC[name]
    sensor = make_sim_sensor(name)
    assert sensor.beams == beams
    assert sensor.columns == columns
    assert sensor.elevations_deg[0] == pytest.approx(top)
    assert sensor.elevations_deg[-1] == pytest.approx(bottom)
    assert np.all(np.diff(sensor.elevations_deg) < 0)


def test_hdl64_has_two_laser_blocks():
    steps = -np.diff(make_sim_sensor("hdl64").elevations_deg)
    assert steps[:31] == pytest.approx(np.full(31, 1 / 3), abs=2e-3)  # upper block, 1/3 deg
    assert np.all(steps[32:] > 0.5)  # lower block, about 1/2 deg


def test_column_options():
    assert make_sim_sensor("os1_128", columns=2048).columns == 2048
    with pytest.raises(ConfigError, match="columns"):
        make_sim_sensor("os1_128", columns=999)
    with pytest.raises(ConfigError, match="unknown sensor"):
        make_sim_sensor("hdl128")
    with pytest.raises(ConfigError, match="cannot be simulated"):
        make_sim_sensor("lms151")


def _room_scene(half: float = 20.0) -> WorldScene:
    """A closed concrete box around the origin: every ray hits a wall."""
    mesh = MeshBuilder()
    mesh.add(boxes([[0.0, 0.0]], -half, [[2 * half, 2 * half, 2 * half]]), Material.CONCRETE)
    return WorldScene(mesh.build(None, (-half, -half, half, half)))


@pytest.mark.parametrize("name", SIM_SENSORS)
def test_points_per_sweep_and_angles_in_a_closed_room(name):
    sensor = make_sim_sensor(name, elevation_error_deg=0.0, range_offset_m=0.0, range_noise_m=0.0)
    poses = np.repeat(np.eye(4)[None], sensor.columns, axis=0)
    sweep = render_sweep(_room_scene(), sensor, poses, np.eye(4), np.random.default_rng(0), dropouts=False)
    beams, _, _, columns = SPEC[name]
    assert len(sweep.points) == beams * columns
    ranges = np.linalg.norm(sweep.points, axis=1)
    elevation = np.degrees(np.arcsin(sweep.points[:, 2] / ranges))
    np.testing.assert_allclose(elevation, sensor.elevations_deg[sweep.ring], atol=1e-6)
    azimuth = np.arctan2(sweep.points[:, 1], sweep.points[:, 0])
    expected = np.repeat(sensor.azimuths(), beams)
    np.testing.assert_allclose(np.angle(np.exp(1j * (azimuth - expected))), 0.0, atol=1e-6)
    # A point on a wall of the 40 m box lies between 20 m (face centre) and 20*sqrt(3) m (corner).
    assert ranges.min() >= 20.0 - 1e-3 and ranges.max() <= 20.0 * np.sqrt(3) + 1e-3


def test_calibration_error_bends_the_scan_but_not_the_reported_angles():
    ideal = make_sim_sensor(
        "vlp16", elevation_error_deg=0.0, range_offset_m=0.0, range_noise_m=0.0, elevation_bias_deg=0.0
    )
    real = make_sim_sensor(
        "vlp16", elevation_error_deg=0.2, range_offset_m=0.0, range_noise_m=0.0, elevation_bias_deg=0.0
    )
    poses = np.repeat(np.eye(4)[None], ideal.columns, axis=0)
    a = render_sweep(_room_scene(), ideal, poses, np.eye(4), np.random.default_rng(0), dropouts=False)
    b = render_sweep(_room_scene(), real, poses, np.eye(4), np.random.default_rng(0), dropouts=False)
    ra, rb = np.linalg.norm(a.points, axis=1), np.linalg.norm(b.points, axis=1)
    # Same nominal directions reported, different ranges because the light went elsewhere.
    np.testing.assert_allclose(a.points / ra[:, None], b.points / rb[:, None], atol=1e-9)
    assert np.abs(ra - rb).max() > 0.01


def test_hdl64_bends_a_flat_road_like_kitti_and_the_kitti_correction_flattens_it():
    mesh = MeshBuilder()
    mesh.add(boxes([[0.0, 0.0]], -1.83, [[400.0, 400.0, 0.1]]), Material.ASPHALT)  # road surface at z = -1.73
    scene = WorldScene(mesh.build(None, (-200.0, -200.0, 200.0, 200.0)))
    sensor = make_sim_sensor("hdl64", elevation_error_deg=0.0, range_offset_m=0.0, range_noise_m=0.0)
    poses = np.repeat(np.eye(4)[None], sensor.columns, axis=0)
    points = render_sweep(scene, sensor, poses, np.eye(4), np.random.default_rng(0), dropouts=False).points

    def bend_deg(cloud):  # slope of height against horizontal range: 0 for a flat road seen right
        horizontal = np.linalg.norm(cloud[:, :2], axis=1)
        near = (horizontal > 5.0) & (horizontal < 40.0)
        return np.degrees(np.arctan(np.polyfit(horizontal[near], cloud[near, 2], 1)[0]))

    # KITTI's HDL-64E: the road sinks with range, by about the 0.22 deg the real beams point higher
    assert -0.3 < bend_deg(points) < -0.15
    residual = abs(bend_deg(correct_kitti_scan(points)))
    assert residual < 0.22 - KITTI_VERTICAL_CORRECTION_DEG + 0.01


def test_ranges_inside_sensor_limits(short_vlp16):
    profile = get_sensor("vlp16")
    for index in (0, len(short_vlp16) - 1):
        frame = short_vlp16[index]
        ranges = np.linalg.norm(frame.points, axis=1)
        assert ranges.min() >= profile.min_range
        assert ranges.max() <= profile.max_range
        # A VLP-16 sees 16 rings; most of the 16 x 1800 rays return in a town.
        assert set(np.unique(frame.ring)) == set(range(16))
        assert 0.5 * 16 * 1800 < len(frame) <= 16 * 1800
