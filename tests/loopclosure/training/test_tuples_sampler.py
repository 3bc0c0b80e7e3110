import numpy as np
import pytest

from loopclosure.training.sampler import PositivePairBatchSampler
from loopclosure.training.tuples import TestRegion as Region
from loopclosure.training.tuples import build_tuples, split_test_regions
from odometry.base.errors import ConfigError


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


def test_grouped_tuples_pair_only_one_group_and_keep_the_others_out_of_the_negatives():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 80, size=(200, 2))
    groups = rng.integers(0, 3, size=200)
    tuples = build_tuples(xy, 10.0, 25.0, groups=groups)
    for i in range(len(xy)):
        d = np.sqrt(((xy - xy[i]) ** 2).sum(axis=1))
        want = (d <= 10.0) & (np.arange(len(xy)) != i) & (groups == groups[i])
        np.testing.assert_array_equal(tuples.positives[i], np.flatnonzero(want))
        np.testing.assert_array_equal(tuples.non_negatives[i], np.flatnonzero(d <= 25.0))
    batch = rng.choice(len(xy), size=50, replace=False)
    pos, neg = tuples.masks(batch)
    d = np.linalg.norm(xy[batch][:, None] - xy[batch][None], axis=2)
    other_group_near = (d <= 10.0) & (groups[batch][:, None] != groups[batch][None, :])
    assert other_group_near.any()
    assert not pos.numpy()[other_group_near].any() and not neg.numpy()[other_group_near].any()
    for a, i in enumerate(batch):
        for b, j in enumerate(batch):
            assert bool(pos[a, b]) == (j in tuples.positives[i])
    with pytest.raises(ConfigError, match="one label per element"):
        build_tuples(xy, 10.0, 25.0, groups=groups[:-1])


def test_validation_recall_with_groups_is_the_protocol_over_same_group_pairs():
    from eval.protocols.pnv import Run, evaluate_runs
    from loopclosure.training.validation import cross_session_recall

    rng = np.random.default_rng(5)
    route = np.cumsum(rng.uniform(2, 6, size=(40, 2)), axis=0)
    sessions, groups, positions, embeddings = [], [], [], []
    for session, group in enumerate([0, 1, 0, 1]):
        xy = route + rng.normal(0, 2.0, size=route.shape)
        sessions += [session] * len(xy)
        groups += [group] * len(xy)
        positions.append(xy)
        embeddings.append(np.column_stack([xy + rng.normal(0, 4.0, size=xy.shape), np.full(len(xy), group)]))
    sessions, groups = np.array(sessions), np.array(groups)
    positions, embeddings = np.concatenate(positions), np.concatenate(embeddings)
    got = cross_session_recall(embeddings, positions, sessions, 10.0, groups)
    r1 = []
    for members in ([0, 2], [1, 3]):
        runs = [Run(f"s{k}", embeddings[sessions == k], positions[sessions == k]) for k in members]
        r1 += [pair.result.recall[0] for pair in evaluate_runs(runs, radius=10.0).pairs]
    assert got["recall1"] == pytest.approx(np.mean(r1))
    assert 0 < got["recall1"] < 100
    assert cross_session_recall(embeddings, positions, sessions, 10.0)["recall1"] != pytest.approx(got["recall1"])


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


def _three_worlds(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Three 200 m worlds of 300 places each, kept apart as ScanSet.place_positions keeps them."""
    worlds = np.repeat(np.arange(3), 300)
    xy = rng.uniform(0, 200, size=(900, 2))
    xy[:, 0] += 10_000.0 * worlds
    return xy, worlds


def test_grouped_sampler_draws_each_batch_from_few_worlds_in_equal_shares():
    xy, worlds = _three_worlds(np.random.default_rng(5))
    tuples = build_tuples(xy, 10.0, 25.0)
    sampler = PositivePairBatchSampler(tuples, batch_size=32, seed=1, worlds=worlds, worlds_per_batch=2)
    batches = sampler.batches()
    anchors = [a for batch in batches for a in batch[0::2]]
    assert len(set(anchors)) == len(anchors)
    # The epoch still sees every element that has a positive (as an anchor or as a partner), and no other.
    assert {i for batch in batches for i in batch} == {i for i in range(len(xy)) if len(tuples.positives[i])}
    full = [batch for batch in batches if len(batch) == 32]
    assert len(full) > 0.8 * len(batches)
    for batch in batches:
        for a, b in zip(batch[0::2], batch[1::2], strict=True):
            assert b in tuples.positives[a]
        assert len(set(worlds[batch])) <= 2
    for batch in full[: len(full) // 2]:  # before the worlds run dry, both worlds give 8 pairs
        assert sorted(np.bincount(worlds[batch], minlength=3)) == [0, 16, 16]
    assert PositivePairBatchSampler(tuples, 32, seed=1, worlds=worlds, worlds_per_batch=2).batches() == batches


def test_ungrouped_sampler_ignores_the_worlds():
    xy, worlds = _three_worlds(np.random.default_rng(6))
    tuples = build_tuples(xy, 10.0, 25.0)
    plain = PositivePairBatchSampler(tuples, batch_size=32, seed=2).batches()
    assert PositivePairBatchSampler(tuples, 32, seed=2, worlds=worlds, worlds_per_batch=0).batches() == plain
    assert max(len(set(worlds[batch])) for batch in plain) == 3
    with pytest.raises(ConfigError, match="worlds has shape"):
        PositivePairBatchSampler(tuples, 32, worlds=worlds[:-1], worlds_per_batch=2)
    with pytest.raises(ConfigError, match="worlds_per_batch"):
        PositivePairBatchSampler(tuples, 32, worlds=worlds, worlds_per_batch=17)
