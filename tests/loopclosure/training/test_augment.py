from types import SimpleNamespace

import numpy as np
import pytest

from loopclosure.training.augment import AugmentConfig, Augmenter


def cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-30, 30, size=(n, 3)), rng.uniform(0, 1, size=n).astype(np.float32)


def test_cartesian_augmentation_is_seeded_and_removes_points():
    points, intensity = cloud()
    aug = Augmenter(AugmentConfig(block_p=1.0))
    a = aug.element(points, intensity, np.random.default_rng(7))
    b = aug.element(points, intensity, np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b[0])
    assert len(a[0]) < len(points) and len(a[0]) == len(a[1])
    # Survivors moved by jitter (clipped at 2 mm) plus one translation shared by the cloud.
    kept = np.isin(intensity, a[1])
    shift = a[0] - points[kept]
    assert np.abs(shift - np.median(shift, axis=0)).max() <= 2 * 0.002 + 1e-12


def test_spherical_order_zeroes_removed_points_like_the_authors():
    points, intensity = cloud()
    out, feats = Augmenter(AugmentConfig(space="spherical", block_p=1.0)).element(
        points, intensity, np.random.default_rng(3)
    )
    assert len(out) == len(points) and len(feats) == len(points)
    assert (np.abs(out).sum(axis=1) == 0).sum() > 0


def test_batch_transform_is_a_small_z_rotation_with_an_optional_flip():
    aug = Augmenter()
    flips = set()
    for seed in range(40):
        m = aug.batch_transform(np.random.default_rng(seed))
        np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-12)
        assert m[2, 2] == 1.0
        flips.add(round(np.linalg.det(m)))
        angle = np.degrees(np.arctan2(abs(m[1, 0]), abs(m[0, 0])))
        assert angle <= 5.0 + 1e-9
    assert flips == {-1, 1}


def test_element_yaw_and_shift_move_the_sensor_rigidly_and_leave_the_authors_draws_alone():
    import pytest

    from odometry.base.errors import ConfigError

    points, intensity = cloud()
    plain = AugmentConfig(remove_max_ratio=0.0, block_p=0.0, jitter_sigma=0.0, translation_delta=0.0)
    moved = Augmenter(plain.model_copy(update={"element_yaw_deg": 180.0, "element_shift_m": 3.0}))
    out, feats = moved.element(points, intensity, np.random.default_rng(5))
    assert np.array_equal(feats, intensity)
    # A rigid motion in the plane: heights and pairwise horizontal distances unchanged, the cloud moved.
    np.testing.assert_allclose(out[:, 2], points[:, 2])
    d_in = np.linalg.norm(points[:50, None, :2] - points[None, :50, :2], axis=2)
    d_out = np.linalg.norm(out[:50, None, :2] - out[None, :50, :2], axis=2)
    np.testing.assert_allclose(d_out, d_in, atol=1e-9)
    assert np.abs(out[:, :2] - points[:, :2]).max() > 1.0
    # With both at 0 (the default) the element transform is the authors', draw for draw.
    default = Augmenter(AugmentConfig())
    a = default.element(points, intensity, np.random.default_rng(9))
    b = Augmenter(AugmentConfig(element_yaw_deg=0.0)).element(points, intensity, np.random.default_rng(9))
    assert np.array_equal(a[0], b[0])
    with pytest.raises(ConfigError, match="space='cartesian'"):
        Augmenter(AugmentConfig(space="spherical", element_shift_m=1.0))


class _OneScan:
    """A scan set of one scan (what `VoxelBatcher` reads of a `ScanSet`)."""

    def __init__(self, points, sensor):
        self.points, self._sensor, self.frame = points, sensor, np.array([7])
        self.sequences, self.source = [SimpleNamespace(uri="sim:campus?seed=9&session=1")], np.array([0])

    def scan(self, i):
        return self.points, np.full(len(self.points), 0.5, dtype=np.float32)

    def sensor(self, i):
        return self._sensor


def test_an_erased_block_holding_every_point_in_range_leaves_the_element_unaugmented():
    from loopclosure.preprocess import PreprocessConfig
    from loopclosure.training.data import VoxelBatcher
    from odometry.base.sensors import get_sensor

    rng = np.random.default_rng(3)
    near = rng.normal(0.0, 2.0, (1000, 3))  # everything within the 60 m range limit...
    angle = rng.uniform(0, 2 * np.pi, 500)
    ring = np.column_stack([100 * np.cos(angle), 100 * np.sin(angle), rng.normal(0, 1, 500)])  # ...and beyond it
    # A square erased block of a third of the [-100, 100] m box always covers the cluster at the origin.
    config = AugmentConfig(remove_max_ratio=0.0, block_p=1.0, block_scale=(0.33, 0.33), block_ratio=(1.0, 1.0))
    preprocess = PreprocessConfig(max_range=60.0)
    batcher = VoxelBatcher(_OneScan(np.vstack([near, ring]), get_sensor("hdl64")), preprocess, Augmenter(config))
    (voxels,) = batcher.batch([0], seed=[1, 2, 3])
    transform = batcher.augmenter.batch_transform(np.random.default_rng([1, 2, 3, 2**31 - 1]))
    plain = VoxelBatcher(_OneScan(np.vstack([near, ring]) @ transform, get_sensor("hdl64")), preprocess)
    expected = plain.voxels(0)
    assert len(voxels.coordinates) == len(expected.coordinates) > 0
    np.testing.assert_array_equal(np.asarray(voxels.coordinates), np.asarray(expected.coordinates))


def test_a_training_scan_without_points_in_range_is_named_by_sequence_and_frame():
    from loopclosure.preprocess import PreprocessConfig
    from loopclosure.training.data import VoxelBatcher
    from odometry.base.errors import EmptyScanError
    from odometry.base.sensors import get_sensor

    angle = np.random.default_rng(0).uniform(0, 2 * np.pi, 300)
    far = np.column_stack([100 * np.cos(angle), 100 * np.sin(angle), np.zeros(300)])
    batcher = VoxelBatcher(
        _OneScan(far, get_sensor("hdl64")), PreprocessConfig(max_range=60.0), Augmenter(AugmentConfig())
    )
    with pytest.raises(EmptyScanError, match=r"sim:campus\?seed=9&session=1: frame 7: no point left within the range"):
        batcher.batch([0], seed=[1, 2, 3])
