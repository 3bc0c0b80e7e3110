import os
from pathlib import Path

import numpy as np
import pytest

from loopclosure.preprocess import (
    CARTESIAN_QUANTIZATION,
    SPHERICAL_QUANTIZATION,
    PreparedPoints,
    PreprocessConfig,
    equalize_intensity,
    prepare_points,
    preprocess,
    quantize,
    to_spherical,
)
from odometry.base.errors import ConfigError, DataError, EmptyScanError, NonFiniteError
from odometry.base.sensors import get_sensor


def random_scan(n=2000, seed=0, scale=20.0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * [scale, scale, 2.0]
    intensity = rng.integers(0, 256, size=n).astype(np.float64)
    return points, intensity


def test_spherical_conversion_matches_the_papers_example():
    r, theta, phi = to_spherical(np.array([[2.0, 2.0, 2.0]]))[0]
    assert r == pytest.approx(3.4641, abs=1e-4)
    assert theta == pytest.approx(45.0)
    assert phi == pytest.approx(54.7356, abs=1e-4)


def test_theta_lies_in_0_360_and_phi_offset_is_subtracted():
    points = np.array([[1.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [1.0, -1e-12, 0.0]])
    sph = to_spherical(points, phi_offset_deg=88.0)
    np.testing.assert_allclose(sph[:3, 1], [315.0, 180.0, 90.0])
    assert 0.0 <= sph[3, 1] < 360.0
    np.testing.assert_allclose(sph[:, 2], [90.0 - 88.0, 90.0 - 88.0, 45.0 - 88.0, 2.0])
    prepared = prepare_points(np.array([[2.0, 2.0, 2.0]]), np.array([0.5]), "hdl64")
    assert prepared.coordinates[0, 2] == pytest.approx(54.7356 - 88.0, abs=1e-4)


def reference_equalization(values, bins=256):
    # The definition in the paper: CDF of a 256-bin histogram over [min, max], read at the bin centres.
    counts, edges = np.histogram(values, bins=bins, range=(values.min(), values.max()))
    cdf = np.cumsum(counts) / counts.sum()
    centres = (edges[:-1] + edges[1:]) / 2
    return np.interp(values, centres, cdf)


def test_equalisation_is_in_unit_interval_monotone_and_matches_the_definition():
    rng = np.random.default_rng(3)
    raw = np.concatenate([rng.gamma(2.0, 300.0, 5000), [0.0, 4095.0]])
    out = equalize_intensity(raw)
    assert out.min() > 0.0 and out.max() == pytest.approx(1.0)
    order = np.argsort(raw, kind="stable")
    assert np.all(np.diff(out[order]) >= 0.0)
    np.testing.assert_allclose(out, reference_equalization(raw), atol=1e-12)


def test_equalisation_runs_only_where_the_sensor_needs_it():
    points, intensity = random_scan()
    vlp16 = prepare_points(points, intensity, "vlp16", PreprocessConfig(range_filter=False))
    np.testing.assert_allclose(vlp16.features, reference_equalization(intensity), atol=1e-6)
    reflectance = intensity / 255.0
    kitti = prepare_points(points, reflectance, "hdl64", PreprocessConfig(range_filter=False))
    np.testing.assert_allclose(kitti.features, reflectance.astype(np.float32))
    # A "normalised" sensor that reports values outside [0, 1] is equalised all the same (documented fallback).
    mislabeled = prepare_points(points, intensity, "hdl64", PreprocessConfig(range_filter=False))
    assert mislabeled.features.max() <= 1.0 and mislabeled.features.min() > 0.0
    never = prepare_points(points, intensity, "vlp16", PreprocessConfig(range_filter=False, equalize="never"))
    np.testing.assert_allclose(never.features, intensity)


def test_range_filter_uses_the_sensor_limits_and_drops_origin_points():
    points = np.array([[1.0, 0, 0], [0, 30.0, 0], [70.0, 0, 0], [0, 0, 59.0], [0, 0, 0], [2e-5, 0, 0]])
    intensity = np.arange(len(points), dtype=float)
    kept = prepare_points(points, intensity, "os1_128", PreprocessConfig(equalize="never"))
    np.testing.assert_allclose(kept.features, [1.0, 3.0])
    unfiltered = prepare_points(points, intensity, "os1_128", PreprocessConfig(equalize="never", range_filter=False))
    np.testing.assert_allclose(unfiltered.features, [0.0, 1.0, 2.0, 3.0])
    custom = prepare_points(points, intensity, "os1_128", PreprocessConfig(equalize="never", max_range=80.0))
    np.testing.assert_allclose(custom.features, [1.0, 2.0, 3.0])


def reference_quantize(coords, features, sizes):
    first, sums, counts = {}, {}, {}
    for c, f in zip(coords, features, strict=True):
        key = tuple(int(v) for v in np.floor(c / sizes))
        first.setdefault(key, f)
        sums[key] = sums.get(key, 0.0) + f
        counts[key] = counts.get(key, 0) + 1
    keys = list(first)
    return np.array(keys), np.array([first[k] for k in keys]), np.array([sums[k] / counts[k] for k in keys])


def test_quantisation_keeps_first_occurrence_order_and_floors_negatives():
    rng = np.random.default_rng(1)
    coords = rng.uniform(-1.0, 1.0, size=(3000, 3))
    features = rng.random(3000).astype(np.float32)
    sizes = np.array([0.1, 0.25, 0.5])
    keys, first, mean = reference_quantize(coords, features, sizes)
    voxels = quantize(PreparedPoints(coords, features), sizes, "first")
    np.testing.assert_array_equal(voxels.coordinates, keys)
    np.testing.assert_array_equal(voxels.features[:, 0], first)
    assert voxels.coordinates.dtype == np.int32 and voxels.coordinates.min() < 0
    averaged = quantize(PreparedPoints(coords, features), sizes, "mean")
    np.testing.assert_array_equal(averaged.coordinates, keys)
    np.testing.assert_allclose(averaged.features[:, 0], mean, rtol=1e-6)
    assert quantize(
        PreparedPoints(np.array([[-0.05, 0.0, 0.05]]), np.ones(1)), np.full(3, 0.1)
    ).coordinates.tolist() == [[-1, 0, 0]]


def test_quantisation_sizes_come_from_config_then_sensor_then_defaults():
    vlp16 = get_sensor("vlp16")
    np.testing.assert_allclose(PreprocessConfig().quantization_for(vlp16), SPHERICAL_QUANTIZATION)
    tuned = vlp16.with_overrides(quantization=(2.5, 2.0, 0.42))
    np.testing.assert_allclose(PreprocessConfig().quantization_for(tuned), (2.5, 2.0, 0.42))
    explicit = PreprocessConfig(quantization=(0.2, 1.0, 1.0))
    np.testing.assert_allclose(explicit.quantization_for(tuned), (0.2, 1.0, 1.0))
    np.testing.assert_allclose(PreprocessConfig.variant("i").quantization_for(tuned), CARTESIAN_QUANTIZATION)


def test_oxford_benchmark_preset_quantises_normalised_clouds_at_0_01():
    rng = np.random.default_rng(8)
    cloud = rng.uniform(-1, 1, size=(4096, 3))
    voxels = preprocess(cloud, None, "oxford", PreprocessConfig.oxford_benchmark())
    assert len(voxels.coordinates) == len(np.unique(np.floor(cloud / 0.01), axis=0))
    assert np.all(voxels.features == 1.0) and np.abs(voxels.coordinates).max() <= 100


def test_variants_choose_coordinates_and_features():
    points, intensity = random_scan()
    config = dict(range_filter=False)
    s = preprocess(points, None, "vlp16", PreprocessConfig.variant("s", **config))
    assert np.all(s.features == 1.0)
    i = prepare_points(points, intensity, "vlp16", PreprocessConfig.variant("i", **config))
    np.testing.assert_allclose(i.coordinates, points)
    assert i.features.max() <= 1.0 and len(np.unique(i.features)) > 10
    si = prepare_points(points, intensity, "vlp16", PreprocessConfig.variant("si", **config))
    np.testing.assert_allclose(si.coordinates, to_spherical(points, 75.0))
    cart = preprocess(points, None, "vlp16", PreprocessConfig.variant("cartesian", **config))
    assert {tuple(c) for c in cart.coordinates} == {tuple(c) for c in np.floor(points / 0.1).astype(int)}
    with pytest.raises(DataError):
        PreprocessConfig.variant("xyz")


def test_seeded_shuffle_is_reproducible_and_keeps_the_voxel_set():
    points, intensity = random_scan(5000)
    config = PreprocessConfig(shuffle_seed=7, range_filter=False, quantization=(2.0, 10.0, 10.0))
    a = preprocess(points, intensity, "vlp16", config)
    b = preprocess(points, intensity, "vlp16", config)
    np.testing.assert_array_equal(a.coordinates, b.coordinates)
    np.testing.assert_array_equal(a.features, b.features)
    plain = preprocess(points, intensity, "vlp16", PreprocessConfig(range_filter=False, quantization=(2.0, 10.0, 10.0)))
    assert {tuple(c) for c in plain.coordinates} == {tuple(c) for c in a.coordinates}
    assert not np.array_equal(np.sort(plain.features[:, 0]), np.sort(a.features[:, 0]))


def test_config_round_trips_through_a_dict():
    config = PreprocessConfig.variant("s", quantization=(0.2, 1.0, 1.0), voxel_feature="mean")
    assert PreprocessConfig.from_dict(config.to_dict()) == config


def test_bad_scans_raise_clear_errors():
    with pytest.raises(EmptyScanError, match="no points"):
        preprocess(np.zeros((0, 3)), np.zeros(0), "vlp16")
    with pytest.raises(EmptyScanError, match="range limits"):
        preprocess(np.array([[0.5, 0.0, 0.0], [100.0, 0.0, 0.0]]), np.ones(2), "os1_128")
    points, intensity = random_scan(50)
    points[3, 1] = np.nan
    with pytest.raises(NonFiniteError, match="NaN"):
        preprocess(points, intensity, "vlp16")
    with pytest.raises(DataError, match="intensity"):
        preprocess(random_scan(50)[0], None, "vlp16")
    with pytest.raises(DataError, match="49 intensity values for 50 points"):
        preprocess(random_scan(50)[0], np.ones(49), "vlp16")
    with pytest.raises(DataError, match="shape"):
        preprocess(np.ones((10, 2)), np.ones(10), "vlp16")
    with pytest.raises(DataError, match="points hold bool values"):
        preprocess(np.ones((10, 3), dtype=bool), np.ones(10), "vlp16")
    with pytest.raises(DataError, match="intensity holds <U1 values"):
        preprocess(random_scan(10)[0], np.array(list("abcdefghij")), "vlp16")
    points, intensity = random_scan(50)
    intensity[7] = np.inf
    with pytest.raises(NonFiniteError, match="intensity holds NaN or inf"):
        preprocess(points, intensity, "vlp16")


def test_quantisation_agrees_with_the_sparse_engines_sparse_quantize():
    from loopclosure import sparse as ME

    points, intensity = random_scan(4000, seed=5)
    prepared = prepare_points(points, intensity, "vlp16", PreprocessConfig(range_filter=False))
    sizes = PreprocessConfig().quantization_for(get_sensor("vlp16"))
    for mode in ("first", "mean"):
        ours = quantize(prepared, sizes, mode)
        coords, feats = ME.sparse_quantize(
            prepared.coordinates, prepared.features.reshape(-1, 1), quantization_size=sizes, mode=mode
        )
        np.testing.assert_array_equal(ours.coordinates, coords.numpy())
        np.testing.assert_allclose(ours.features, feats.numpy(), rtol=1e-6)


def numpy_reference_voxels(points, intensity, sensor, config):
    """The pipeline written with numpy and skimage alone (the implementation before the compiled kernels)."""
    from skimage.exposure import equalize_hist

    sensor = get_sensor(sensor)
    points = np.asarray(points)[:, :3].astype(np.float64)
    keep = ~(np.abs(points) < 1e-4).all(axis=1)
    if config.range_filter:
        lo = sensor.min_range if config.min_range is None else config.min_range
        hi = sensor.max_range if config.max_range is None else config.max_range
        ranges = np.linalg.norm(points, axis=1)
        keep &= (ranges >= lo) & (ranges <= hi)
    keep = np.flatnonzero(keep)
    if config.shuffle_seed is not None:
        keep = keep[np.random.default_rng(config.shuffle_seed).permutation(len(keep))]
    points, intensity = points[keep], np.asarray(intensity, dtype=np.float64)[keep]
    if config.coordinates == "spherical":
        x, y, z = points.T
        r = np.sqrt(x * x + y * y + z * z)
        theta = np.degrees(np.arctan2(y, x))
        theta = np.where(theta < 0.0, theta + 360.0, theta)
        phi = np.degrees(np.arccos(np.clip(z / r, -1.0, 1.0))) - sensor.phi_offset_deg
        coordinates = np.stack([r, theta, phi], axis=1)
    else:
        coordinates = points
    equalise = config.equalize == "always" or (
        config.equalize == "auto" and not (sensor.intensity_normalized and 0 <= intensity.min() <= intensity.max() <= 1)
    )
    features = (equalize_hist(intensity, nbins=256) if equalise else intensity).astype(np.float32)
    cells = np.floor(coordinates / config.quantization_for(sensor)).astype(np.int64)
    low, span = cells.min(0), np.ptp(cells, 0) + 1
    keys = ((cells[:, 0] - low[0]) * span[1] + cells[:, 1] - low[1]) * span[2] + cells[:, 2] - low[2]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    if config.voxel_feature == "first":
        voxel_features = features[first[order]]
    else:
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        of_point = rank[inverse.reshape(-1)]
        voxel_features = (
            np.bincount(of_point, weights=features, minlength=len(order)) / np.bincount(of_point, minlength=len(order))
        ).astype(np.float32)
    return coordinates, features, cells[first[order]].astype(np.int32), voxel_features.reshape(-1, 1)


@pytest.mark.parametrize(
    "config",
    [
        PreprocessConfig(),
        PreprocessConfig(equalize="always", voxel_feature="mean"),
        PreprocessConfig(quantization=(1.0, 4.0, 3.75), shuffle_seed=7, max_range=60.0, equalize="always"),
        PreprocessConfig(coordinates="cartesian", range_filter=False, equalize="never"),
        PreprocessConfig(range_filter=False, equalize="always", quantization=(0.05, 0.5, 0.5)),
    ],
)
def test_compiled_pipeline_is_bit_identical_to_the_numpy_reference(config):
    scans = [random_scan(20000, seed=5, scale=25.0)]
    root = os.environ.get("LOOPCLOSURE_TEST_DATA")
    if root:  # a real HDL-64E scan: KITTI reflectance in [0, 1], ground rings, ~124k points
        raw = np.fromfile(Path(root) / "kitti/sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
        scans.append((raw[:, :3], raw[:, 3]))
    points, intensity = scans[0]
    points[:50] = 0.0  # origin padding rows
    intensity[:10] = intensity[10]  # ties in the histogram
    for points, intensity in scans:
        prepared = prepare_points(points, intensity, "hdl64", config)
        voxels = quantize(prepared, config.quantization_for(get_sensor("hdl64")), config.voxel_feature)
        coordinates, features, cells, voxel_features = numpy_reference_voxels(points, intensity, "hdl64", config)
        assert np.array_equal(prepared.coordinates, coordinates)
        assert np.array_equal(prepared.features, features)
        assert np.array_equal(voxels.coordinates, cells) and voxels.coordinates.dtype == np.int32
        assert np.array_equal(voxels.features, voxel_features)


def test_equalisation_equals_skimage_on_constant_and_tied_intensity():
    from skimage.exposure import equalize_hist

    rng = np.random.default_rng(1)
    for values in (np.full(100, 7.0), rng.integers(0, 4, 1000).astype(float), rng.random(3), np.array([2.5])):
        assert np.array_equal(equalize_intensity(values), equalize_hist(values, nbins=256))


def authors_literal_voxels(pc: np.ndarray, phi_offset: float) -> dict:
    """The MinkUNeXt-SI authors' steps, point by point as their loader does (pnv_raw.py, spherical_coords.py,
    ME.utils.sparse_quantize on torch tensors), with numpy 1.21's scalar promotion written out: a float32 angle
    plus or minus a Python number was a float64. No shuffle. Returns {voxel: feature}."""
    import torch
    from skimage.exposure import equalize_hist

    rows = []
    for point in pc:
        if (np.abs(point[:3]) < 1e-4).all():
            continue
        r = np.linalg.norm(point[:3])
        theta = np.rad2deg(np.arctan2(point[1], point[0]))
        if theta < 0:
            theta = np.float64(theta) + 360
        phi = np.float64(np.rad2deg(np.arccos(point[2] / r))) - phi_offset
        rows.append([r, theta, phi, point[3]])
    pc = np.array(rows)
    pc[:, 3] = equalize_hist(pc[:, 3])
    cloud, reflec = torch.tensor(pc[:, :3], dtype=torch.float), torch.tensor(pc[:, 3], dtype=torch.float)
    cells = (cloud / torch.Tensor([0.1, 2.0, 1.875])).floor().int()
    voxels = {}
    for cell, feature in zip(map(tuple, cells.tolist()), reflec.tolist(), strict=True):
        voxels.setdefault(cell, feature)  # the first point of each voxel
    return voxels


@pytest.mark.parametrize(("dataset", "stored"), [("kitti", np.float32), ("oxford", np.float64)])
def test_authors_preset_reproduces_their_pipeline_bit_for_bit(dataset, stored):
    root = os.environ.get("LOOPCLOSURE_TEST_DATA")
    if root is None:
        pytest.skip("LOOPCLOSURE_TEST_DATA is not set: no real KITTI scan on this machine")
    raw = np.fromfile(Path(root) / "kitti/sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    pc = raw.astype(stored)  # KITTI / USyd files are float32; IntensityOxford float64 (same real geometry here)
    pc[:20, :3] = 0.0  # rows the authors skip as "at the origin"
    config = PreprocessConfig.authors(dataset)
    sensor = get_sensor("hdl64")
    voxels = config.voxelize(prepare_points(pc[:, :3], pc[:, 3], sensor, config), sensor)
    ours = {tuple(c): float(f) for c, f in zip(voxels.coordinates.tolist(), voxels.features[:, 0], strict=True)}
    theirs = authors_literal_voxels(pc, sensor.phi_offset_deg)
    assert len(ours) == len(theirs) > 10_000
    assert ours == theirs
    default = preprocess(pc[:, :3], pc[:, 3], sensor)  # not the authors': the sensor's range, no equalisation
    assert len(default.coordinates) != len(voxels.coordinates)


def test_authors_nclt_preset_applies_their_horizontal_and_height_filter():
    points = np.array([[10.0, 0, -1.0], [79.9, 10.0, -2.0], [10.0, 0, 0.0], [90.0, 0, -3.0], [3.0, 4.0, -0.6]])
    prepared = prepare_points(points, np.arange(5.0), "hdl32", PreprocessConfig.authors("nclt"))
    assert np.allclose(prepared.coordinates[:, 0], np.linalg.norm(points[[0, 4]], axis=1))  # (79.9, 10) lies past 80 m
    with pytest.raises(ConfigError, match="no authors' preset for dataset 'arvc'"):
        PreprocessConfig.authors("arvc")


def test_headerless_authors_checkpoints_get_the_authors_preprocessing(tmp_path):
    import torch

    from loopclosure.models.checkpoint import load_checkpoint
    from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig

    model = MinkUNeXt(MinkUNeXtConfig(width=0.125), seed=0)
    torch.save(model.state_dict(), tmp_path / "authors.pth")
    header = load_checkpoint(tmp_path / "authors.pth").header
    assert header.authors_layout and header.preprocess == PreprocessConfig.authors()
