import numpy as np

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
