import warnings

import numpy as np
import pytest
import torch

import loopclosure.descriptor as descriptor_module
from loopclosure.descriptor import (
    DESCRIPTORS,
    MinkUNeXtDescriptor,
    ScanContextDescriptor,
    SensorMismatchWarning,
    load_descriptor,
)
from loopclosure.models.checkpoint import save_checkpoint
from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
from loopclosure.preprocess import PreprocessConfig
from odometry.base.errors import ConfigError, DataError, EmptyScanError, NonFiniteError, WeightsError

TINY = MinkUNeXtConfig(width=0.125)  # tests only check plumbing and determinism: the smallest sensible width


def small_scan(seed=0, n=800):
    """A VLP-16-sized street: ground, two walls and poles, with 8-bit intensity."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi, n)
    rho = rng.uniform(3, 35, n)
    z = np.where(rng.random(n) < 0.5, -1.6, rng.uniform(-1.6, 4.0, n))
    points = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], 1)
    points[: n // 4, 1] = 6.0 + rng.normal(0, 0.05, n // 4)  # a wall
    return points, rng.integers(0, 256, n).astype(np.float32)


@pytest.fixture(scope="module")
def compact():
    return load_descriptor("minkunext-si", weights=None, random_init=True, seed=0, model_config=TINY, sensor="vlp16")


def test_registry_names_both_descriptors():
    assert set(DESCRIPTORS) == {"minkunext-si", "scancontext"}
    assert isinstance(load_descriptor("scancontext"), ScanContextDescriptor)
    with pytest.raises(ConfigError, match="unknown descriptor 'pointnetvlad'"):
        load_descriptor("pointnetvlad")


def test_missing_default_weights_explain_what_to_do(monkeypatch, tmp_path):
    monkeypatch.setattr(descriptor_module, "DEFAULT_WEIGHTS", tmp_path / "minkunext_si_default.pt")
    with pytest.raises(WeightsError, match="no default MinkUNeXt-SI weights are installed.*weights=PATH"):
        load_descriptor("minkunext-si")
    with pytest.raises(WeightsError, match="random_init=True"):
        load_descriptor("minkunext-si", weights=None)
    with pytest.raises(ConfigError):
        load_descriptor("minkunext-si", weights=tmp_path / "x.pt", random_init=True)


def test_descriptor_shape_and_determinism_across_runs(compact):
    points, intensity = small_scan()
    first = compact.describe(points, intensity)
    assert first.shape == (compact.dim,) == (512,) and first.dtype == np.float32 and np.isfinite(first).all()
    np.testing.assert_array_equal(compact.describe(points, intensity), first)
    again = load_descriptor("minkunext-si", weights=None, random_init=True, seed=0, model_config=TINY)
    other = load_descriptor("minkunext-si", weights=None, random_init=True, seed=1, model_config=TINY)
    reference = compact.model.state_dict()
    assert all(torch.equal(v, again.model.state_dict()[k]) for k, v in reference.items())
    assert not all(torch.equal(v, other.model.state_dict()[k]) for k, v in reference.items())
    assert compact.model.training is False


def test_descriptor_is_identical_for_one_and_two_threads(compact, engine_workers_uncapped):
    points, intensity = small_scan(3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = compact.describe(points, intensity)
        torch.set_num_threads(2)
        two = compact.describe(points, intensity)
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_array_equal(one, two)


def test_describe_many_is_one_batch_matching_single_scans(compact, monkeypatch):
    scans = [small_scan(s) for s in (0, 1)]
    calls = []
    forward = compact.model.forward
    monkeypatch.setattr(compact.model, "forward", lambda x: calls.append(x.batch_size) or forward(x))
    batch = compact.describe_many(scans)
    assert calls == [2] and batch.shape == (2, 512)
    singles = np.stack([compact.describe(p, i) for p, i in scans])
    np.testing.assert_allclose(batch, singles, rtol=1e-5, atol=1e-6)
    assert not np.allclose(batch[0], batch[1])
    np.testing.assert_array_equal(compact.retrieval_key(batch), batch)
    distance, yaw = compact.distance(batch[0], batch[1])
    assert yaw is None and distance == pytest.approx(float(np.linalg.norm(batch[0] - batch[1])), rel=1e-6)


def test_bad_input_raises_clear_errors(compact):
    points, intensity = small_scan()
    with pytest.raises(EmptyScanError, match="no points") as single:
        compact.describe(np.zeros((0, 3)), np.zeros(0))
    assert "batch" not in str(single.value)
    with pytest.raises(EmptyScanError, match="range limits"):
        compact.describe(points * 100.0, intensity)
    bad = points.copy()
    bad[10] = np.nan
    with pytest.raises(NonFiniteError):
        compact.describe(bad, intensity)
    with pytest.raises(DataError, match="uses intensity"):
        compact.describe(points, None)
    with pytest.raises(EmptyScanError, match="scan 1 of the batch"):
        compact.describe_many([(points, intensity), (points[:0], intensity[:0])])


def test_no_intensity_variant_needs_no_intensity():
    s_variant = load_descriptor(
        "minkunext-si",
        weights=None,
        random_init=True,
        model_config=TINY,
        preprocess=PreprocessConfig.variant("s"),
        sensor="vlp16",
    )
    points, intensity = small_scan()
    np.testing.assert_array_equal(s_variant.describe(points, None), s_variant.describe(points, intensity))


def test_checkpoint_path_loads_and_warns_for_other_sensors(tmp_path):
    model = MinkUNeXt(TINY, seed=2)
    path = tmp_path / "usyd.pt"
    save_checkpoint(path, model, PreprocessConfig(), sensors=["vlp16"], training_data="synthetic")
    loaded = load_descriptor(path)
    assert isinstance(loaded, MinkUNeXtDescriptor) and loaded.trained_sensors == ("vlp16",)
    points, intensity = small_scan()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reference = loaded.describe(points, intensity)  # no sensor given: the trained one, no warning
        assert loaded.resolve_sensor("usyd").name == "vlp16"  # an alias of the trained sensor: no warning
    with pytest.warns(SensorMismatchWarning, match="trained on \\['vlp16'\\], not on 'hdl64'"):
        other = loaded.describe(points, intensity, sensor="hdl64")
    assert not np.array_equal(other, reference)  # hdl64's phi offset and range limits were applied
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded.resolve_sensor("hdl64")  # warned once per sensor
    torch.save({"backbone.conv0.kernel": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(WeightsError, match="other.pth.*not a MinkUNeXt"):
        load_descriptor(tmp_path / "other.pth")
    with pytest.raises(WeightsError, match="does not exist"):
        load_descriptor(tmp_path / "missing.pth")


def kitti_scan(root, seq, frame):
    scan = np.fromfile(root / "kitti" / "sequences" / seq / "velodyne" / f"{frame:06d}.bin", np.float32)
    scan = scan.reshape(-1, 4)
    return scan[:, :3], scan[:, 3]


def test_kitti_descriptor_is_finite_and_deterministic(test_data):
    desc = load_descriptor("minkunext-si", weights=None, random_init=True, seed=0, model_config=TINY, sensor="kitti")
    points, intensity = kitti_scan(test_data, "00", 0)
    points, intensity = points[::3], intensity[::3]  # every third point of a real scan keeps the test short
    a = desc.describe(points, intensity)
    b = desc.describe(points, intensity)
    assert np.isfinite(a).all() and np.abs(a).sum() > 0
    np.testing.assert_array_equal(a, b)


def test_simulated_vlp16_scan_with_raw_intensity():
    pytest.importorskip("odometry.sim")
    from odometry.datasets import open_sequence

    sequence = open_sequence("sim:town?seed=1&sensor=vlp16&frames=2&length_m=60")
    frame = sequence[0]
    assert frame.intensity.max() > 1.0  # the sensor's 8-bit scale: the SI preprocessing equalises it
    desc = load_descriptor("minkunext-si", weights=None, random_init=True, seed=0, model_config=TINY)
    a = desc.describe(frame.points, frame.intensity, sensor=sequence.sensor)
    np.testing.assert_array_equal(a, desc.describe(frame.points, frame.intensity, sensor=sequence.sensor))
    assert np.isfinite(a).all()
    sc = load_descriptor("scancontext")
    images = [sc.describe(f.points) for f in (sequence[0], sequence[1])]
    assert sc.distance(images[0], images[0])[0] == pytest.approx(0.0, abs=1e-9)
    assert 0.0 < sc.distance(images[1], images[0])[0] < 0.3
