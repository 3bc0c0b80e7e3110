import numpy as np
import pytest

from loopclosure.errors import ConfigError
from loopclosure.training.sampler import PositivePairBatchSampler
from loopclosure.training.tuples import TestRegion as Region
from loopclosure.training.tuples import build_tuples, split_test_regions


def test_tuples_match_brute_force_distances():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 120, size=(300, 2))
    tuples = build_tuples(xy, positive_radius=10.0, non_negative_radius=25.0)
    for i in range(len(xy)):
        d = np.sqrt(((xy - xy[i]) ** 2).sum(axis=1))
        np.testing.assert_array_equal(tuples.positives[i], np.flatnonzero((d <= 10.0) & (np.arange(len(xy)) != i)))
        np.testing.assert_array_equal(tuples.non_negatives[i], np.flatnonzero(d <= 25.0))
    batch = rng.choice(len(xy), size=40, replace=False)
    pos, neg = tuples.masks(batch)
    for a, i in enumerate(batch):
        for b, j in enumerate(batch):
            assert bool(pos[a, b]) == (j in tuples.positives[i])
            assert bool(neg[a, b]) == (j not in tuples.non_negatives[i])


def test_test_region_split_keeps_training_out_of_the_buffer():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 400, size=(3000, 2))
    regions = [Region.square(50, 50, 100), Region.box(300, 300, 40)]
    split = split_test_regions(xy, regions, buffer=10.0)
    assert len(split.train) + len(split.test) + len(split.dropped) == len(xy)
    assert len(np.intersect1d(split.train, split.test)) == 0
    for i in split.train:
        x, y = xy[i]
        for r in regions:
            dx = max(r.x_min - x, 0.0, x - r.x_max)
            dy = max(r.y_min - y, 0.0, y - r.y_max)
            assert np.hypot(dx, dy) > 10.0
    for i in split.test:
        assert any(r.x_min <= xy[i, 0] <= r.x_max and r.y_min <= xy[i, 1] <= r.y_max for r in regions)
    assert len(split.dropped) > 0 and len(split.test) > 0


def test_bad_radii_raise():
    with pytest.raises(ConfigError):
        build_tuples(np.zeros((3, 2)), positive_radius=30.0, non_negative_radius=25.0)


def test_sampler_pairs_are_positives_and_cover_the_epoch_once():
    rng = np.random.default_rng(2)
    xy = np.concatenate([rng.uniform(0, 200, size=(400, 2)), [[1000.0, 1000.0]]])  # one element without positives
    tuples = build_tuples(xy, 10.0, 25.0)
    sampler = PositivePairBatchSampler(tuples, batch_size=64, seed=3)
    batches = sampler.batches()
    assert all(4 <= len(b) <= 64 and len(b) % 2 == 0 for b in batches)
    anchors = []
    for batch in batches:
        for a, b in zip(batch[0::2], batch[1::2], strict=True):
            assert b in tuples.positives[a]
            anchors.append(a)
    assert len(set(anchors)) == len(anchors)  # every element is an anchor at most once
    assert 400 not in {i for b in batches for i in b}
    # Same seed and epoch: same batches; another epoch: different ones.
    assert PositivePairBatchSampler(tuples, 64, seed=3).batches() == batches
    sampler.set_epoch(1)
    assert sampler.batches() != batches


def test_sampler_multiple_of_trims_batches():
    xy = np.random.default_rng(4).uniform(0, 60, size=(101, 2))
    sampler = PositivePairBatchSampler(build_tuples(xy), batch_size=24, seed=0, multiple_of=8)
    assert all(len(b) % 8 == 0 for b in sampler.batches())
