"""Revisit conditions, query/database construction, first-hit ranks and Wilson intervals against brute force
and reference formulas; the benchmark's wiring with oracle descriptors; its worlds kept apart from training."""

import math
import re
from pathlib import Path

import numpy as np
import pytest

from loopclosure.recall import euclidean_ranker, one_percent_threshold
from loopclosure.training import revisit_bench as bench
from loopclosure.training.revisits import (
    CROSS_SENSOR,
    LATERAL,
    OPPOSITE_DIR,
    SAME_DIR,
    SEASON,
    Places,
    first_hit_ranks,
    query_conditions,
    select_queries,
    spread_along,
    true_neighbours,
    wilson_interval,
)

RADIUS = 10.0


def brute_force_condition(qx, qy, qyaw, qsession, database, radius=RADIUS) -> str:
    """The module docstring's table, one pair at a time with math and plain loops."""
    pairs = []
    for dx, dy, dyaw, dsession in database:
        if math.hypot(qx - dx, qy - dy) > radius:
            continue
        turn = abs(math.degrees(math.atan2(math.sin(qyaw - dyaw), math.cos(qyaw - dyaw))))
        # Distance of the query from the line through (dx, dy) along dyaw: the 2-D cross product.
        lateral = abs(math.cos(dyaw) * (qy - dy) - math.sin(dyaw) * (qx - dx))
        pairs.append((turn, lateral, dsession == qsession))
    if not pairs:
        return ""
    same = all(p[2] for p in pairs)
    other = not any(p[2] for p in pairs)
    aligned = all(p[0] < 45 for p in pairs)
    if aligned and all(p[1] < 3 for p in pairs):
        return SAME_DIR if same else SEASON if other else ""
    if all(p[0] > 135 for p in pairs) and same:
        return OPPOSITE_DIR
    if aligned and all(3 <= p[1] <= 8 for p in pairs) and same:
        return LATERAL
    return ""


def random_scene(rng, queries=400):
    """A database drive along x and back along a parallel street, and queries scattered near it."""
    xs = np.arange(0.0, 200.0, 3.0)
    database = np.concatenate(
        [
            np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs), np.zeros_like(xs)]),
            np.column_stack([xs[::-1], np.full_like(xs, 40.0), np.full_like(xs, np.pi), np.zeros_like(xs)]),
        ]
    )
    database[:, 2] += rng.normal(0, 0.05, len(database))
    q = np.column_stack(
        [
            rng.uniform(-10, 210, queries),
            rng.choice([0.0, 3.5, 40.0, 43.5, 20.0], queries) + rng.normal(0, 1.5, queries),
            rng.choice([0.0, np.pi, np.pi / 2], queries) + rng.normal(0, 0.3, queries),
            rng.integers(0, 2, queries),
        ]
    )
    as_places = lambda a: Places(a[:, :2].copy(), a[:, 2].copy(), a[:, 3].astype(np.int64))  # noqa: E731
    return q, database, as_places(q), as_places(database)


def test_conditions_match_brute_force_on_random_poses():
    rng = np.random.default_rng(5)
    q, database, queries, places = random_scene(rng)
    got = query_conditions(queries, places, RADIUS)
    expected = [brute_force_condition(*row, database) for row in q]
    assert list(got) == expected
    counts = {c: expected.count(c) for c in (SAME_DIR, OPPOSITE_DIR, LATERAL, SEASON, "")}
    assert all(n > 10 for n in counts.values()), counts  # the scene exercises every branch


@pytest.mark.parametrize(
    ("query", "expected"),
    [
        ((50.0, 0.4, 0.05, 0), SAME_DIR),
        ((50.0, 0.4, 0.05, 2), SEASON),
        ((50.0, 3.5, np.pi, 0), OPPOSITE_DIR),
        ((50.0, 3.5, 0.0, 0), LATERAL),
        ((50.0, 3.5, 0.0, 1), ""),  # lateral and another season: two changes at once
        ((50.0, -2.0, np.pi / 2, 0), ""),  # crossing the street
        ((50.0, 30.0, 0.0, 0), ""),  # no true neighbour
        ((2.0, 0.0, 0.0, 0), SAME_DIR),  # at the database's start: fewer neighbours, still all agree
    ],
)
def test_conditions_of_hand_made_revisits(query, expected):
    xs = np.arange(0.0, 100.0, 3.0)
    database = Places(np.column_stack([xs, np.zeros_like(xs)]), np.zeros_like(xs), np.zeros(len(xs), np.int64))
    x, y, yaw, session = query
    queries = Places(np.array([[x, y]]), np.array([yaw]), np.array([session]))
    assert query_conditions(queries, database, RADIUS)[0] == expected


def test_a_place_the_database_drove_both_ways_has_no_condition():
    xs = np.arange(0.0, 60.0, 3.0)
    xy = np.concatenate([np.column_stack([xs, np.zeros_like(xs)]), np.column_stack([xs[::-1], np.full_like(xs, 3.5)])])
    yaw = np.concatenate([np.zeros_like(xs), np.full_like(xs, np.pi)])
    database = Places(xy, yaw, np.zeros(len(xy), np.int64))
    queries = Places(np.array([[30.0, 0.2], [30.0, 3.3]]), np.array([0.0, np.pi]), np.zeros(2, np.int64))
    assert list(query_conditions(queries, database, RADIUS)) == ["", ""]


def test_true_neighbours_match_brute_force():
    rng = np.random.default_rng(1)
    _, _, queries, database = random_scene(rng, 50)
    found = true_neighbours(queries, database, RADIUS)
    for q in range(len(queries)):
        distances = np.hypot(*(database.xy - queries.xy[q]).T)
        np.testing.assert_array_equal(found[q], np.flatnonzero(distances <= RADIUS))


def test_spread_along_keeps_the_spacing_the_count_and_the_extent():
    xy = np.column_stack([np.arange(0.0, 500.0, 1.0), np.zeros(500)])
    candidates = np.flatnonzero((np.arange(500) % 50) < 30)  # 30 m of candidates in every 50 m
    chosen = spread_along(xy, candidates, 20, 5.0)
    assert len(chosen) == 20 and set(chosen) <= set(candidates)
    assert np.all(np.diff(xy[chosen, 0]) >= 5.0)
    assert chosen[0] == candidates[0] and xy[chosen[-1], 0] > 440  # spread over the whole drive
    # Greedy reference: walk the candidates, keep one whenever 5 m have passed since the last kept.
    greedy = [candidates[0]]
    for c in candidates[1:]:
        if xy[c, 0] - xy[greedy[-1], 0] >= 5.0:
            greedy.append(c)
    assert set(chosen) <= set(greedy)
    np.testing.assert_array_equal(spread_along(xy, candidates, 10_000, 5.0), greedy)


def test_select_queries_picks_only_frames_of_the_condition():
    t = np.arange(0.0, 150.0, 1.0)
    drive = Places(np.column_stack([t, np.full_like(t, 3.5)]), np.full_like(t, np.pi), np.zeros(len(t), np.int64))
    drive.xy[60:80, 1] = 20.0  # a detour: no true neighbour there
    xs = np.arange(0.0, 150.0, 3.0)
    database = Places(np.column_stack([xs, np.zeros_like(xs)]), np.zeros_like(xs), np.zeros(len(xs), np.int64))
    chosen = select_queries(drive, database, OPPOSITE_DIR, 12, RADIUS, 5.0)
    assert len(chosen) == 12
    expected = [
        i for i in range(len(t)) if brute_force_condition(*drive.xy[i], np.pi, 0, _rows(database)) == OPPOSITE_DIR
    ]
    assert set(chosen) <= set(expected) and not set(chosen) & set(range(60, 80))
    assert len(select_queries(drive, database, SAME_DIR, 12, RADIUS, 5.0)) == 0


def _rows(places: Places):
    return [(*xy, yaw, s) for xy, yaw, s in zip(places.xy, places.yaw, places.session, strict=True)]


@pytest.mark.parametrize(
    ("size", "threshold"), [(1, 1), (149, 1), (150, 2), (250, 2), (251, 3), (262, 3), (350, 4), (2000, 20)]
)
def test_one_percent_of_the_database_with_python_rounding(size, threshold):
    assert one_percent_threshold(size) == threshold


def test_first_hit_ranks_match_a_sort_of_all_distances():
    rng = np.random.default_rng(3)
    database, queries = rng.normal(size=(80, 6)), rng.normal(size=(40, 6))
    neighbours = [rng.choice(80, rng.integers(0, 5), replace=False) for _ in range(40)]
    ranks = first_hit_ranks(database, queries, neighbours, euclidean_ranker, 7)
    for i, query in enumerate(queries):
        order = np.argsort(np.linalg.norm(database - query, axis=1))[:7]
        hits = [j for j, d in enumerate(order) if d in set(neighbours[i])]
        assert ranks[i] == (hits[0] if hits else -1)


@pytest.mark.parametrize(("k", "n"), [(0, 10), (10, 10), (37, 48), (1, 300), (150, 300), (299, 300)])
def test_wilson_interval_is_the_root_pair_of_its_quadratic(k, n):
    # Wilson: the p with (k/n - p)^2 = z^2 p (1 - p) / n, i.e. (1 + z²/n) p² - (2 k/n + z²/n) p + (k/n)² = 0.
    z = 1.959964
    p = k / n
    roots = np.sort(np.roots([1 + z * z / n, -(2 * p + z * z / n), p * p]).real)
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(100 * roots[0], abs=1e-6)
    assert high == pytest.approx(100 * roots[1], abs=1e-6)
    assert low <= 100 * p <= high


def test_wilson_interval_published_values_and_no_trials():
    assert wilson_interval(0, 10)[1] == pytest.approx(27.75, abs=0.01)  # the "rule of three" case, 95 %
    assert wilson_interval(10, 10)[0] == pytest.approx(72.25, abs=0.01)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def tiny_plan() -> bench.WorldPlan:
    """Two query drives over a 120 m database (no simulator): same_dir and opposite_dir."""
    xs = np.arange(0.0, 120.0, 3.0)
    database = Places(np.column_stack([xs, np.zeros_like(xs)]), np.zeros_like(xs), np.zeros(len(xs), np.int64))
    queries = []
    for drive, y, yaw in ((bench.QUERY_DRIVES[0], 0.3, 0.0), (bench.QUERY_DRIVES[1], 3.5, np.pi)):
        qx = np.arange(5.0, 115.0, 10.0)
        places = Places(np.column_stack([qx, np.full_like(qx, y)]), np.full_like(qx, yaw), np.zeros(len(qx), np.int64))
        assert set(query_conditions(places, database, RADIUS)) == {drive.condition}
        queries.append(bench.QuerySet(drive, np.arange(len(qx)), places, true_neighbours(places, database, RADIUS)))
    return bench.WorldPlan(7, np.arange(len(xs)), database, queries)


def descriptors_of(plan, scramble=None):
    """Descriptors = positions (an oracle), optionally a random permutation of the database rows (no signal)."""
    database = plan.database_places.xy if scramble is None else plan.database_places.xy[scramble]
    return [database] + [q.places.xy for q in plan.queries]


def test_search_with_an_oracle_finds_every_place_and_counts_cross_sensor_pairs():
    plan = tiny_plan()
    outcomes = bench.Outcomes()
    sensors = ("vlp16", "hdl64", "os1_128")
    bench.search(plan, {s: descriptors_of(plan) for s in sensors}, "oracle", euclidean_ranker, outcomes)
    result = bench.RevisitResult(outcomes, {(7, s): len(plan.database) for s in sensors})
    figures = result.figures("oracle", sensors)
    per_drive = len(plan.queries[0].frames)
    assert figures["queries_vlp16"] == 2 * per_drive
    assert figures["queries_same_dir"] == figures["queries_opposite_dir"] == 3 * per_drive
    assert figures["queries_cross_sensor"] == 3 * 2 * per_drive  # ordered pairs, same_dir queries only
    assert figures["queries_lateral"] == 0 and math.isnan(figures["recall1_oracle_lateral"])
    assert figures["queries_cross_vlp16_in_hdl64"] == figures["queries_cross_hdl64_in_vlp16"] == per_drive
    assert figures["recall1_oracle_cross_os1_128_in_vlp16"] == 100.0
    for name in (*sensors, SAME_DIR, OPPOSITE_DIR, CROSS_SENSOR):
        assert figures[f"recall1_oracle_{name}"] == 100.0
        assert figures[f"recall1_oracle_{name}_ci95"] == pytest.approx(
            list(wilson_interval(figures[f"queries_{name}"], figures[f"queries_{name}"]))
        )
    assert figures["database_scans_min"] == 40


def test_search_without_signal_scores_about_chance():
    plan = tiny_plan()
    outcomes = bench.Outcomes()
    scramble = np.random.default_rng(0).permutation(len(plan.database))
    bench.search(plan, {"vlp16": descriptors_of(plan, scramble)}, "noise", euclidean_ranker, outcomes)
    figures = bench.RevisitResult(outcomes, {(7, "vlp16"): 40}).figures("noise", ["vlp16"])
    assert figures["recall1_noise_vlp16"] < 50.0


def test_benchmark_worlds_are_apart_from_each_other_and_from_every_training_config():
    held_out, validation = set(bench.HELD_OUT_WORLDS), set(bench.VALIDATION_WORLDS)
    assert len(held_out) >= 3 and len(validation) >= 3 and not held_out & validation
    configs = Path(bench.__file__).parents[1] / "configs"
    trained = {int(s) for path in configs.glob("*.yaml") for s in re.findall(r"seed=(\d+)", path.read_text())}
    assert {101, 106} <= trained  # the shipped multi-sensor config was read
    assert not (held_out | validation) & trained


def test_world_plan_on_simulated_poses():
    small = bench.RevisitBenchmark(length_m=250.0, queries=6)
    plan = bench.plan_world(201, small)
    assert len(plan.database) > 40
    database_rows = _rows(plan.database_places)
    for query_set in plan.queries:
        assert len(query_set.frames) > 0, query_set.drive
        for x, y, yaw, session in _rows(query_set.places):
            assert brute_force_condition(x, y, yaw, session, database_rows) == query_set.drive.condition
    by_condition = {}
    for query_set in plan.queries:
        by_condition.setdefault(query_set.drive.condition, []).extend(query_set.frames)
    assert len(by_condition[SAME_DIR]) == 6
    # One driver for every drive=1 drive: the season queries sit exactly where the same_dir ones do.
    assert sorted(by_condition[SEASON]) == sorted(by_condition[SAME_DIR])


def test_the_benchmark_database_makes_one_percent_more_than_one_scan():
    plan = bench.plan_world(bench.HELD_OUT_WORLDS[0])
    assert len(plan.database) > 200 and one_percent_threshold(len(plan.database)) >= 2
    counts = {}
    for query_set in plan.queries:
        counts[query_set.drive.condition] = counts.get(query_set.drive.condition, 0) + len(query_set.frames)
    assert counts == {SAME_DIR: 30, OPPOSITE_DIR: 30, LATERAL: 30, SEASON: 30}
