"""The revisit benchmark: simulated campuses revisited under chosen conditions, recall per LiDAR and condition.

Every world is ``sim:campus?seed=S&sessions=4&length_m=900`` (the world of four sessions' routes). The
database is session 0's drive (summer), one scan every `DATABASE_SPACING_M` metres: about 300 scans, so
Recall@1% looks at the first 3 answers. The queries come from other drives over the same route:

=============  ===============================================================================
condition      query drive (options of ``sim:campus``)
=============  ===============================================================================
same_dir       ``drive=1``: another driver, traffic and sensor noise; same season and parked cars
opposite_dir   ``drive=1&reverse=1``: the route backwards, in the lane of that direction (3.5 m over)
lateral        ``drive=1&lane_m=3.5``: the same direction one lane over (the campus has two lanes)
season         ``session=1, 2, 3&route=0&drive=1``: autumn, winter, spring, other parked cars and traffic
cross_sensor   the same_dir queries rendered with another LiDAR than the database (all ordered pairs)
=============  ===============================================================================

A drive's frames are classified from their poses against the database (`revisits.query_conditions`); only
frames whose condition is the drive's are queries, `QUERIES` per condition, world and LiDAR, spread along
the drive. True neighbours lie within `RADIUS_M`. The ``drive=1`` drives share one driver: the season
queries are the same_dir queries' poses (a third of them in each season), so these two conditions differ in
the season alone. Each LiDAR's own queries (every condition but cross_sensor) give its Recall@1 and
Recall@1%; each condition pools the LiDARs.

Worlds: `HELD_OUT_WORLDS` only report (never train, select or tune on them); `VALIDATION_WORLDS` choose
between training runs. Neither overlaps the training configs' worlds (a test checks). Scans are rendered
once into ``cache_dir``. From a training script::

    result = evaluate({"candidate": Method(descriptor.describe_many)}, VALIDATION_WORLDS)
    result.figures("candidate")["recall1_candidate_same_dir"]
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from loopclosure.descriptor import Scan
from loopclosure.recall import Ranker, euclidean_ranker, one_percent_threshold
from loopclosure.training.data import ScanSet, spaced_frames
from loopclosure.training.revisits import (
    CONDITIONS,
    CROSS_SENSOR,
    LATERAL,
    OPPOSITE_DIR,
    SAME_DIR,
    SEASON,
    Places,
    first_hit_ranks,
    select_queries,
    true_neighbours,
    wilson_interval,
)
from odometry.base.errors import ConfigError
from odometry.base.progress import progress_bar
from odometry.base.sensors import SensorProfile

HELD_OUT_WORLDS = (201, 202, 203)
VALIDATION_WORLDS = (301, 302, 303)
SPLITS = {"test": HELD_OUT_WORLDS, "val": VALIDATION_WORLDS}
SENSORS = ("vlp16", "hdl32", "hdl64", "os1_128")
CACHE_DIR = "~/.cache/loopclosure/eval"


@dataclass(frozen=True)
class Drive:
    """A drive over the database's route: its session, its ``sim:campus`` options, the condition its
    queries are taken under, and which of that condition's queries are its own (``part`` = (i, n): the
    i-th of every n)."""

    condition: str
    session: int
    options: str = ""
    part: tuple[int, int] = (0, 1)


DATABASE = Drive("", 0)
QUERY_DRIVES = (
    Drive(SAME_DIR, 0, "&drive=1"),
    Drive(OPPOSITE_DIR, 0, "&drive=1&reverse=1"),
    Drive(LATERAL, 0, "&drive=1&lane_m=3.5"),
    Drive(SEASON, 1, "&route=0&drive=1", (0, 3)),
    Drive(SEASON, 2, "&route=0&drive=1", (1, 3)),
    Drive(SEASON, 3, "&route=0&drive=1", (2, 3)),
)


@dataclass(frozen=True)
class RevisitBenchmark:
    """What the benchmark renders and asks (the defaults are the benchmark; tests shrink them).

    Attributes:
        length_m: length of every drive (the campus is built around four sessions' routes of this length).
        database_spacing_m: one database scan every this many metres (about 260 scans at 900 m).
        queries: queries per condition, world and LiDAR.
        query_spacing_m: queries of one drive lie at least this far apart along it.
        radius_m: true neighbours lie within this distance.
        drives: the query drives.
    """

    length_m: float = 900.0
    database_spacing_m: float = 3.0
    queries: int = 30
    query_spacing_m: float = 5.0
    radius_m: float = 10.0
    drives: tuple[Drive, ...] = QUERY_DRIVES

    def uri(self, drive: Drive, seed: int, sensor: str) -> str:
        return (
            f"sim:campus?seed={seed}&sessions=4&length_m={self.length_m:g}&sensor={sensor}"
            f"&session={drive.session}{drive.options}"
        )


BENCHMARK = RevisitBenchmark()
#: ``--quick``: the same database, 12 queries per condition (run on the first world only).
QUICK = RevisitBenchmark(queries=12)


@dataclass(frozen=True)
class Method:
    """How a descriptor is computed (``describe(scans, sensor) -> (B, dim)``, e.g. ``Descriptor.describe_many``)
    and searched (``ranker``)."""

    describe: Callable[[Sequence[Scan], SensorProfile], np.ndarray]
    ranker: Ranker = euclidean_ranker


@dataclass
class QuerySet:
    """The query frames of one drive, their places and each one's true neighbours in the database."""

    drive: Drive
    frames: np.ndarray
    places: Places
    neighbours: list[np.ndarray]


@dataclass
class WorldPlan:
    """The frames of one world's database and query drives (the same for every LiDAR)."""

    seed: int
    database: np.ndarray
    database_places: Places
    queries: list[QuerySet]

    def frames(self) -> list[tuple[Drive, np.ndarray]]:
        """(drive, frames) of the database, then of every query drive: what is rendered per LiDAR."""
        return [(DATABASE, self.database)] + [(q.drive, q.frames) for q in self.queries]


def plan_world(seed: int, benchmark: RevisitBenchmark = BENCHMARK) -> WorldPlan:
    """Database frames and each drive's query frames, chosen from the poses alone (nothing is rendered)."""
    from odometry.datasets import open_sequence

    def places(drive: Drive) -> Places:
        return Places.from_poses(open_sequence(benchmark.uri(drive, seed, SENSORS[0])).gt_poses, drive.session)

    database_all = places(DATABASE)
    frames = spaced_frames(database_all.xy, benchmark.database_spacing_m)
    database = database_all.subset(frames)
    queries = []
    for drive in benchmark.drives:
        drive_places = places(drive)
        chosen = select_queries(
            drive_places, database, drive.condition, benchmark.queries, benchmark.radius_m, benchmark.query_spacing_m
        )
        chosen = chosen[drive.part[0] :: drive.part[1]]
        chosen_places = drive_places.subset(chosen)
        neighbours = true_neighbours(chosen_places, database, benchmark.radius_m)
        queries.append(QuerySet(drive, chosen, chosen_places, neighbours))
    return WorldPlan(seed, frames, database, queries)


@dataclass
class Outcomes:
    """One row per evaluated query: which method, world, LiDARs and condition, and the rank of its first
    true neighbour among the answers (-1: not among the first ``threshold``)."""

    method: list[str] = field(default_factory=list)
    world: list[int] = field(default_factory=list)
    query_sensor: list[str] = field(default_factory=list)
    database_sensor: list[str] = field(default_factory=list)
    condition: list[str] = field(default_factory=list)
    rank: list[int] = field(default_factory=list)
    threshold: list[int] = field(default_factory=list)

    def add(self, method: str, world: int, sensors: tuple[str, str], condition: str, ranks, threshold: int) -> None:
        for rank in ranks:
            self.method.append(method)
            self.world.append(world)
            self.query_sensor.append(sensors[0])
            self.database_sensor.append(sensors[1])
            self.condition.append(condition)
            self.rank.append(int(rank))
            self.threshold.append(int(threshold))

    def column(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name))


@dataclass
class RevisitResult:
    """Outcomes of every query and method, the database sizes and where the time went."""

    outcomes: Outcomes
    database_sizes: dict[tuple[int, str], int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    scans: dict[str, int] = field(default_factory=dict)

    def figures(self, method: str, sensors: Sequence[str] = SENSORS) -> dict[str, float | int | list[float]]:
        """``recall1[pct]_<method>_<LiDAR|condition>`` in percent with ``..._ci95`` = [lo, hi] (Wilson),
        ``queries_<LiDAR|condition>``, the cross_sensor pairs one by one (``..._cross_<query>_in_<database>``)
        and ``database_scans_min``."""
        o = self.outcomes
        mine = o.column("method") == method
        same_sensor = o.column("query_sensor") == o.column("database_sensor")
        rank, threshold = o.column("rank"), o.column("threshold")
        hits = {"recall1": rank == 0, "recall1pct": (rank >= 0) & (rank < threshold)}
        out: dict[str, float | int | list[float]] = {}

        def report(name: str, rows: np.ndarray) -> None:
            rows = rows & mine
            for key, hit in hits.items():
                n, k = int(rows.sum()), int((hit & rows).sum())
                out[f"{key}_{method}_{name}"] = 100.0 * k / n if n else float("nan")
                out[f"{key}_{method}_{name}_ci95"] = list(wilson_interval(k, n))
            out[f"queries_{name}"] = int(rows.sum())

        for sensor in sensors:
            report(sensor, same_sensor & (o.column("query_sensor") == sensor))
        for condition in CONDITIONS:
            report(
                condition,
                (~same_sensor if condition == CROSS_SENSOR else same_sensor) & (o.column("condition") == condition),
            )
        for q_sensor in sensors:
            for db_sensor in (s for s in sensors if s != q_sensor):
                pair = (o.column("query_sensor") == q_sensor) & (o.column("database_sensor") == db_sensor)
                report(f"cross_{q_sensor}_in_{db_sensor}", pair)
        out["database_scans_min"] = min(self.database_sizes.values()) if self.database_sizes else 0
        return out


def search(
    plan: WorldPlan, descriptors: Mapping[str, list[np.ndarray]], method: str, ranker: Ranker, outcomes: Outcomes
) -> None:
    """Every LiDAR's queries in its own database, and its same_dir queries in every other LiDAR's (cross_sensor).

    ``descriptors[sensor]`` holds the descriptors of ``plan.frames()`` in that order, rendered with ``sensor``.
    """
    threshold = one_percent_threshold(len(plan.database))
    for db_sensor, db_rows in descriptors.items():
        for q_sensor, q_rows in descriptors.items():
            for query_set, queries in zip(plan.queries, q_rows[1:], strict=True):
                condition = query_set.drive.condition if q_sensor == db_sensor else CROSS_SENSOR
                if q_sensor != db_sensor and query_set.drive.condition != SAME_DIR:
                    continue
                ranks = first_hit_ranks(db_rows[0], queries, query_set.neighbours, ranker, threshold)
                outcomes.add(method, plan.seed, (q_sensor, db_sensor), condition, ranks, threshold)


def evaluate(
    methods: Mapping[str, Method],
    worlds: Sequence[int] = VALIDATION_WORLDS,
    sensors: Sequence[str] = SENSORS,
    benchmark: RevisitBenchmark = BENCHMARK,
    cache_dir: str | Path | None = CACHE_DIR,
    render_workers: int = 1,
    show_progress: bool = True,
) -> RevisitResult:
    """Render (once, into ``cache_dir``), describe and search every world's database and queries with every
    method; the figures come from `RevisitResult.figures`.

    With a cache, ``render_workers`` background processes render the next (world, LiDAR) while this one
    describes the current one (0: render here, in turn). ``seconds["render"]`` is the rendering time (in the
    workers, so partly hidden behind the describing), ``seconds["wait"]`` the time spent waiting for it;
    ``..._cpu`` entries are the CPU seconds of the same work (steadier than wall time on a shared machine).
    """
    if not worlds:
        raise ConfigError("the revisit benchmark needs at least one world")
    cache = None if cache_dir is None else Path(cache_dir).expanduser()
    plans = {seed: plan_world(seed, benchmark) for seed in worlds}
    units = [(seed, sensor) for seed in worlds for sensor in sensors]
    jobs = [[(benchmark.uri(d, seed, sensor), frames) for d, frames in plans[seed].frames()] for seed, sensor in units]
    result = RevisitResult(
        Outcomes(),
        seconds=dict.fromkeys(
            ["render", "render_cpu", "wait"] + [f"describe_{m}{c}" for m in methods for c in ("", "_cpu")], 0.0
        ),
    )
    result.scans = {"rendered": 0, "described": 0}
    with progress_bar(transient=not show_progress) as bar, _Renderer(jobs, cache, render_workers) as renderer:
        descriptors: dict[tuple[str, str], list[np.ndarray]] = {}
        for unit, (seed, sensor) in enumerate(units):
            start = time.perf_counter()
            rendered, seconds, cpu = renderer.wait(unit, bar, f"world {seed} {sensor}: rendering")
            result.scans["rendered"] += rendered
            result.seconds["render"] += seconds
            result.seconds["render_cpu"] += cpu
            result.seconds["wait"] += time.perf_counter() - start
            sets = [_scan_set(uri, frames, cache) for uri, frames in jobs[unit]]
            for name, method in methods.items():
                descriptors[name, sensor] = _describe_drives(sets, name, method, bar, f"world {seed} {sensor}", result)
            result.scans["described"] += sum(len(s) for s in sets)  # by each method
            result.database_sizes[seed, sensor] = len(plans[seed].database)
            if unit + 1 == len(units) or units[unit + 1][0] != seed:
                for name, method in methods.items():
                    per_sensor = {s: descriptors.pop((name, s)) for s in sensors}
                    search(plans[seed], per_sensor, name, method.ranker, result.outcomes)
    return result


def render_missing(jobs: list[tuple[str, np.ndarray]], cache_dir: str | None) -> tuple[int, float, float]:
    """Render into the cache the frames of each URI that it lacks; (scans rendered, wall and CPU seconds)."""
    start, start_cpu, count = time.perf_counter(), time.process_time(), 0
    if cache_dir is not None:
        for uri, frames in jobs:
            scans = _scan_set(uri, frames, Path(cache_dir))
            count += sum(not scans.cache_path(i).exists() for i in range(len(scans)))
            scans.fill_cache()
    return count, time.perf_counter() - start, time.process_time() - start_cpu


class _Renderer:
    """Renders unit after unit ahead of the caller, in ``workers`` spawned processes (or in turn with 0)."""

    def __init__(self, jobs: list, cache: Path | None, workers: int):
        self.jobs, self.cache, self.workers = jobs, None if cache is None else str(cache), workers
        self.futures: dict = {}
        self.pool = None

    def __enter__(self) -> _Renderer:
        if self.workers > 0 and self.cache is not None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
            for unit in range(min(self.workers, len(self.jobs))):
                self.futures[unit] = self.pool.submit(render_missing, self.jobs[unit], self.cache)
        return self

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def wait(self, unit: int, bar, label: str) -> tuple[int, float, float]:
        """Wait until ``unit`` is rendered (showing progress) and start the next one; `render_missing`'s answer."""
        if self.pool is None:
            return render_missing(self.jobs[unit], self.cache)
        future = self.futures.pop(unit)
        if not future.done():
            sets = [_scan_set(uri, frames, Path(self.cache)) for uri, frames in self.jobs[unit]]
            paths = [s.cache_path(i) for s in sets for i in range(len(s))]
            task = bar.add_task(label, total=len(paths), unit="scans")
            while not future.done():
                bar.update(task, completed=sum(path.exists() for path in paths))
                time.sleep(1.0)
            bar.remove_task(task)
        if unit + self.workers < len(self.jobs):
            ahead = unit + self.workers
            self.futures[ahead] = self.pool.submit(render_missing, self.jobs[ahead], self.cache)
        return future.result()


def _scan_set(uri: str, frames: np.ndarray, cache: Path | None) -> ScanSet:
    from odometry.datasets import open_sequence

    sequence = open_sequence(uri)
    frames = np.asarray(frames, dtype=np.int64)
    return ScanSet([sequence], np.zeros(len(frames), dtype=np.int64), frames, sequence.gt_poses[frames, :2, 3], cache)


def _describe_drives(sets: list[ScanSet], name: str, method: Method, bar, label: str, result: RevisitResult):
    """Descriptors of every scan of each drive's set (one scan at a time), timed into ``result.seconds``."""
    start, start_cpu = time.perf_counter(), time.process_time()
    task = bar.add_task(f"{label}: {name}", total=sum(len(s) for s in sets), unit="scans")
    out = []
    for scans in sets:
        rows = []
        for i in range(len(scans)):
            rows.append(method.describe([scans.scan(i)], scans.sensor(i))[0])
            bar.advance(task)
        out.append(np.asarray(rows))
    bar.remove_task(task)
    result.seconds[f"describe_{name}"] += time.perf_counter() - start
    result.seconds[f"describe_{name}_cpu"] += time.process_time() - start_cpu
    return out
