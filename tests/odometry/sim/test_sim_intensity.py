"""Intensity in each sensor's native scale, and the information equalised intensity carries."""

import numpy as np
import pytest
from skimage.exposure import equalize_hist

from odometry.base.sensors import get_sensor
from odometry.datasets import open_sequence
from odometry.sim.materials import Material, native_intensity, reflectance_signal


@pytest.mark.parametrize(
    ("sensor", "low", "high", "integer"),
    [
        ("hdl64", 0.0, 1.0, False),
        ("vlp16", 0.0, 255.0, True),
        ("hdl32", 0.0, 255.0, True),
        ("os1_128", 0.0, 4095.0, True),
    ],
)
def test_intensity_scale_per_sensor(sensor, low, high, integer):
    frame = open_sequence(f"sim:town?seed=3&length_m=60&sensor={sensor}&frames=3")[2]
    values = frame.intensity
    assert values.dtype == np.float32
    assert values.min() >= low and values.max() <= high
    if integer:
        np.testing.assert_array_equal(values, np.rint(values))
    else:
        np.testing.assert_allclose(values, np.round(values, 2), atol=1e-6)  # KITTI: 0.01 steps
    if sensor == "os1_128":
        assert values.max() > 1000  # photon counts up to a few thousand, not 8-bit
    assert len(np.unique(values)) > 20


def test_retro_reflective_sign_beats_diffuse_surfaces_in_every_scale():
    rng = np.random.default_rng(0)
    mats = np.array([Material.SIGN, Material.PAINT, Material.CONCRETE, Material.ASPHALT] * 500)
    cos = np.full(len(mats), 0.7)
    ranges = np.full(len(mats), 15.0)
    for name in ("hdl64", "vlp16", "os1_128"):
        profile = get_sensor(name)
        signal = reflectance_signal(mats, cos, ranges, rng)
        values = native_intensity(profile, signal, mats, cos, ranges, rng)
        means = [values[mats == m].mean() for m in (Material.SIGN, Material.PAINT, Material.CONCRETE, Material.ASPHALT)]
        assert means == sorted(means, reverse=True), name
    # Velodyne reports retro-reflectors above 100, diffuse surfaces at or below.
    u8 = native_intensity(get_sensor("vlp16"), reflectance_signal(mats, cos, ranges, rng), mats, cos, ranges, rng)
    assert u8[mats == Material.SIGN].min() > 100 and u8[mats == Material.CONCRETE].max() <= 100


def test_far_and_grazing_returns_are_weaker():
    rng = np.random.default_rng(1)
    mats = np.full(2000, Material.CONCRETE)
    near = reflectance_signal(mats, np.full(2000, 0.9), np.full(2000, 5.0), rng).mean()
    far = reflectance_signal(mats, np.full(2000, 0.9), np.full(2000, 80.0), rng).mean()
    grazing = reflectance_signal(mats, np.full(2000, 0.1), np.full(2000, 5.0), rng).mean()
    assert far < 0.5 * near and grazing < 0.5 * near


def test_lane_markings_stand_out_after_equalisation():
    seq = open_sequence("sim:town?seed=3&length_m=60&sensor=hdl64&frames=12")
    sweep = seq.render(10)
    equalised = equalize_hist(sweep.intensity, nbins=256)
    paint = equalised[sweep.materials == Material.PAINT]
    asphalt = equalised[sweep.materials == Material.ASPHALT]
    assert len(paint) > 100 and len(asphalt) > 1000
    assert np.median(paint) > np.median(asphalt) + 0.3
    # Points alone, with no labels: the brightest tenth of the road-level points is mostly paint.
    road = np.isin(sweep.materials, [Material.PAINT, Material.ASPHALT])
    top = equalised[road] >= np.quantile(equalised[road], 0.97)
    assert (sweep.materials[road][top] == Material.PAINT).mean() > 0.5


def test_hdl64_scan_statistics_resemble_a_real_kitti_scan(test_data):
    """Against a real KITTI 00 scan: point count, range and reflectance distributions of the same order."""
    real = np.fromfile(test_data / "kitti/sequences/00/velodyne/000005.bin", dtype=np.float32).reshape(-1, 4)
    sim = open_sequence("sim:town?seed=1&length_m=150&sensor=hdl64")[100]
    assert 0.7 < len(sim) / len(real) < 1.3
    real_range = np.median(np.linalg.norm(real[:, :3], axis=1))
    sim_range = np.median(np.linalg.norm(sim.points, axis=1))
    assert 0.6 < sim_range / real_range < 1.6
    quartiles = [25, 50, 75]
    np.testing.assert_allclose(np.percentile(sim.intensity, quartiles), np.percentile(real[:, 3], quartiles), atol=0.1)
