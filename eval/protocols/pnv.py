"""PointNetVLAD-style cross-session retrieval over runs (Oxford, USyd, NCLT, ARVC, simulated multi-session worlds).

Every run is both a database and a query set. For each ordered pair of different runs (m, n) the queries of
run n search the whole of run m (`loopclosure.recall.recall_at_n`); the reported Recall@N and Recall@1%
are the unweighted means over those pairs. The true neighbours either come from positions (a radius: the
paper's 25 m Oxford, 10 m USyd, 5 m ARVC) or from the benchmark's own evaluation pickles (`load_pnv_pickles`).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from eval.groundtruth import neighbours_within
from loopclosure.recall import NUM_NEIGHBOURS, Ranker, RecallResult, euclidean_ranker, recall_at_n
from odometry.base.errors import DataError, FileFormatError
from odometry.base.progress import progress_bar

#: True-positive radius (m) per dataset, as the paper evaluates (spec D.4).
PAPER_RADII: dict[str, float] = {
    "oxford": 25.0,
    "university": 25.0,
    "residential": 25.0,
    "business": 25.0,
    "usyd": 10.0,
    "nclt": 25.0,
    "arvc": 5.0,
    "sim": 10.0,
}


@dataclass
class Run:
    """One session: a descriptor and a position per scan; ``query_mask`` picks its queries (all when None)."""

    name: str
    descriptors: np.ndarray
    positions: np.ndarray
    query_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        if len(self.descriptors) != len(self.positions):
            raise DataError(f"run {self.name}: {len(self.descriptors)} descriptors for {len(self.positions)} positions")
        if len(self.descriptors) == 0:
            raise DataError(f"run {self.name} is empty: no scan to use as database or query")

    @property
    def query_indices(self) -> np.ndarray:
        if self.query_mask is None:
            return np.arange(len(self.descriptors))
        return np.flatnonzero(self.query_mask)


@dataclass
class PairResult:
    database: str
    query: str
    result: RecallResult


@dataclass
class CrossSessionResult:
    """Mean Recall@1..25 and Recall@1% over the evaluated ordered pairs, with each pair's figures."""

    recall: np.ndarray
    one_percent: float
    pairs: list[PairResult] = field(default_factory=list)
    skipped_pairs: int = 0

    @property
    def recall_at_1(self) -> float:
        return float(self.recall[0])

    def as_dict(self) -> dict:
        return {
            "recall_at_1": self.recall_at_1,
            "recall_at_1_percent": self.one_percent,
            "recall_at_n": self.recall.tolist(),
            "pairs": [
                {
                    "database": p.database,
                    "query": p.query,
                    "recall_at_1": p.result.recall_at_1,
                    "recall_at_1_percent": p.result.one_percent,
                    "evaluated": p.result.evaluated,
                }
                for p in self.pairs
            ],
            "skipped_pairs": self.skipped_pairs,
        }


TruthFn = Callable[[int, int], list[np.ndarray]]


def mean_over_pairs(
    databases: Seq[np.ndarray],
    query_sets: Seq[np.ndarray],
    truth: TruthFn,
    names: Seq[str],
    exclude_same: bool = True,
    n_max: int = NUM_NEIGHBOURS,
    ranker: Ranker = euclidean_ranker,
) -> CrossSessionResult:
    """The D.2/D.3 loop: every ordered (database m, query n) pair, m != n unless ``exclude_same`` is False.

    Pairs without a single query that has a true neighbour carry no information and are skipped (counted).
    """
    if not databases:
        raise DataError("no run to evaluate")
    pairs, skipped = [], 0
    total = len(databases) * len(query_sets) - (min(len(databases), len(query_sets)) if exclude_same else 0)
    with progress_bar(transient=True) as bar:
        task = bar.add_task("retrieval pairs", total=total, unit="pairs")
        for m, database in enumerate(databases):
            for n, queries in enumerate(query_sets):
                if exclude_same and m == n:
                    continue
                bar.advance(task)
                if len(queries) == 0:
                    skipped += 1
                    continue
                result = recall_at_n(database, queries, truth(m, n), n_max, ranker)
                if result.evaluated == 0:
                    skipped += 1
                    continue
                pairs.append(PairResult(names[m], names[n], result))
    if not pairs:
        raise DataError("no query of any run has a true neighbour in another run: check the radius and positions")
    recall = np.mean([p.result.recall for p in pairs], axis=0)
    return CrossSessionResult(recall, float(np.mean([p.result.one_percent for p in pairs])), pairs, skipped)


def evaluate_runs(
    runs: Seq[Run], radius: float = 25.0, n_max: int = NUM_NEIGHBOURS, ranker: Ranker = euclidean_ranker
) -> CrossSessionResult:
    """Cross-session recall with true neighbours = database scans within ``radius`` metres of the query."""
    if len(runs) < 2:
        raise DataError(f"cross-session retrieval needs at least 2 runs, got {len(runs)}")
    queries = [r.query_indices for r in runs]

    def truth(m: int, n: int) -> list[np.ndarray]:
        return neighbours_within(runs[m].positions, runs[n].positions[queries[n]], radius)

    return mean_over_pairs(
        [r.descriptors for r in runs],
        [r.descriptors[q] for r, q in zip(runs, queries, strict=True)],
        truth,
        [r.name for r in runs],
        n_max=n_max,
        ranker=ranker,
    )


# ------------------------------------------------------------------------------------- benchmark pickles


@dataclass
class PickleSets:
    """The PointNetVLAD evaluation pickles: per run, the database and query entries (``{'query', 'northing', ...}``)."""

    database: list[list[dict]]
    queries: list[list[dict]]

    def positives(self, m: int, n: int) -> list[np.ndarray]:
        """True neighbours in database run m of every query of run n, as stored in the query pickle."""
        return [np.asarray(entry.get(m, []), dtype=np.int64) for entry in self.queries[n]]


#: The only globals an evaluation pickle may name: numpy scalars and arrays (pandas' ``iterrows`` gave the
#: benchmark scripts numpy.float64 positions; positives may be arrays), under numpy 1's and 2's module names,
#: plus what protocol 2 uses for bytes and sets. Dicts, lists, tuples, strings and numbers need no global.
PICKLE_GLOBALS = frozenset(
    {(module, "scalar") for module in ("numpy.core.multiarray", "numpy._core.multiarray")}
    | {(module, "_reconstruct") for module in ("numpy.core.multiarray", "numpy._core.multiarray")}
    | {(module, "_frombuffer") for module in ("numpy.core.numeric", "numpy._core.numeric")}
    | {("numpy", "dtype"), ("numpy", "ndarray"), ("_codecs", "encode")}
    | {(module, name) for module in ("builtins", "__builtin__") for name in ("set", "frozenset")}
)


class PlainDataUnpickler(pickle.Unpickler):
    """Builds plain data only (`PICKLE_GLOBALS`): a pickle naming any other class or function (the way a
    crafted pickle runs code) is refused before that object is built."""

    def find_class(self, module: str, name: str):
        if (module, name) not in PICKLE_GLOBALS:
            raise pickle.UnpicklingError(f"it names {module}.{name}, which is not plain data: refused")
        return super().find_class(module, name)


def _read_pickle(path: Path):
    if not path.is_file():
        raise FileFormatError("evaluation pickle does not exist", path=path)
    try:
        with open(path, "rb") as handle:
            return PlainDataUnpickler(handle).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError, TypeError) as err:
        raise FileFormatError(f"not a readable pickle: {err}", path=path) from None
    except RecursionError:
        raise FileFormatError("not a readable pickle: it nests too deeply", path=path) from None


def _is_real(value) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_)


def _is_index(value) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _runs_of(data, path: Path, key_options: tuple[str, ...]) -> list[list[dict]]:
    if not isinstance(data, list | tuple) or not data:
        raise FileFormatError("expected a non-empty list with one dict per run", path=path)
    runs = []
    for run_no, run in enumerate(data):
        if not isinstance(run, dict):
            raise FileFormatError(f"run {run_no} is a {type(run).__name__}, expected a dict index -> entry", path=path)
        entries = []
        for position, index in enumerate(sorted(run)):
            entry = run[index]
            if index != position:
                raise FileFormatError(f"run {run_no}: entry keys are not 0..{len(run) - 1}", path=path)
            if not isinstance(entry, dict) or not any(k in entry for k in key_options):
                raise FileFormatError(
                    f"run {run_no} entry {index} has no {' or '.join(map(repr, key_options))} field", path=path
                )
            if "northing" not in entry or "easting" not in entry:
                raise FileFormatError(f"run {run_no} entry {index} has no northing/easting", path=path)
            position = (entry["northing"], entry["easting"])
            if not all(_is_real(v) and np.isfinite(v) for v in position):
                raise FileFormatError(
                    f"run {run_no} entry {index}: northing/easting {position} are not numbers", path=path
                )
            entries.append(entry)
        runs.append(entries)
    return runs


def load_pnv_pickles(database_pickle: str | PathLike[str], query_pickle: str | PathLike[str]) -> PickleSets:
    """Read and check ``*_evaluation_database.pickle`` and ``*_evaluation_query.pickle`` (spec D.1)."""
    db_path, q_path = Path(database_pickle), Path(query_pickle)
    keys = ("query", "query_velo")
    database = _runs_of(_read_pickle(db_path), db_path, keys)
    queries = _runs_of(_read_pickle(q_path), q_path, keys)
    for n, run in enumerate(queries):
        for i, entry in enumerate(run):
            for m, positives in ((k, v) for k, v in entry.items() if isinstance(k, int)):
                values = np.asarray(positives, dtype=object).reshape(-1).tolist()
                if not all(_is_index(p) for p in values):
                    raise FileFormatError(f"query run {n} entry {i}: positives in run {m} are not indices", path=q_path)
                if m >= len(database) or any(not 0 <= int(p) < len(database[m]) for p in values):
                    raise FileFormatError(f"query run {n} entry {i}: positives outside database run {m}", path=q_path)
    return PickleSets(database, queries)


def pickle_positions(runs: list[list[dict]]) -> list[np.ndarray]:
    return [np.array([[e["northing"], e["easting"]] for e in run], dtype=np.float64) for run in runs]


def evaluate_pickles(
    sets: PickleSets,
    database_descriptors: Seq[np.ndarray],
    query_descriptors: Seq[np.ndarray],
    exclude_same: bool = True,
    ranker: Ranker = euclidean_ranker,
) -> CrossSessionResult:
    """Recall with the pickles' stored positives (exclude_same=False for the single-pair KITTI set)."""
    if len(database_descriptors) != len(sets.database) or len(query_descriptors) != len(sets.queries):
        raise DataError(
            f"descriptors for {len(database_descriptors)} database / {len(query_descriptors)} query runs, "
            f"the pickles hold {len(sets.database)} / {len(sets.queries)}"
        )
    names = [f"run{i}" for i in range(max(len(sets.database), len(sets.queries)))]
    return mean_over_pairs(
        database_descriptors, query_descriptors, sets.positives, names, exclude_same=exclude_same, ranker=ranker
    )


def runs_from_sequences(sequences, descriptor, every: int = 1) -> list[Run]:
    """Describe every ``every``-th scan of each sequence (which needs `positions`) into a `Run`."""
    from eval.protocols.describe import describe_sequence

    runs = []
    for sequence in sequences:
        positions = sequence.positions
        if positions is None:
            raise DataError(f"{sequence.name} has no ground-truth positions: cannot build retrieval ground truth")
        indices = np.arange(0, len(sequence), every)
        runs.append(Run(sequence.name, describe_sequence(sequence, descriptor, indices), positions[indices]))
    return runs


__all__ = [
    "PAPER_RADII",
    "CrossSessionResult",
    "PickleSets",
    "Run",
    "evaluate_pickles",
    "evaluate_runs",
    "load_pnv_pickles",
    "mean_over_pairs",
    "pickle_positions",
    "runs_from_sequences",
]
