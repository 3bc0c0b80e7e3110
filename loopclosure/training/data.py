"""Training data: scans with positions from sequences, cached on disk, turned into sparse batches.

A `ScanSet` lists every element (which sequence, which frame, where, which sensor) without reading a scan.
Scans are read once (the simulator renders them; real readers decode them) and cached as ``.npz`` files of
float32 points and intensity, so later epochs only pay for loading, augmenting and voxelising.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from loopclosure.preprocess import PreprocessConfig, Voxels, prepare_points
from loopclosure.training.augment import Augmenter
from loopclosure.training.tuples import sequence_positions
from odometry.base.errors import DataError, EmptyScanError
from odometry.base.files import atomic_write, check_room
from odometry.base.processes import Lifeline, lifeline, tie_to_parent
from odometry.base.sensors import SensorProfile


@dataclass
class ScanSet:
    """Elements of a training or evaluation set, drawn from one or more sequences.

    Attributes:
        sequences: the sources (anything with ``__getitem__`` -> frame with ``points``/``intensity``,
            ``sensor``, ``name``, ``positions`` or ``gt_poses``).
        source: (M,) index into ``sequences`` of each element.
        frame: (M,) frame index of each element in its sequence.
        positions: (M, 2) planar positions, metres.
        cache_dir: where scans are cached (None: no cache, every access reads the sequence).
    """

    sequences: list
    source: np.ndarray
    frame: np.ndarray
    positions: np.ndarray
    cache_dir: Path | None = None
    _keys: list[str] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._keys = [_sequence_key(seq) for seq in self.sequences]
        self.worlds = sorted({world_key(seq) for seq in self.sequences})
        self._world_of_source = np.array([self.worlds.index(world_key(seq)) for seq in self.sequences])

    def __len__(self) -> int:
        return len(self.frame)

    def sensor(self, i: int) -> SensorProfile:
        return self.sequences[int(self.source[i])].sensor

    def sensor_labels(self) -> np.ndarray:
        """(M,) index of every element's LiDAR model among the sorted model names of the set."""
        names = np.array([seq.sensor.name for seq in self.sequences])[self.source]
        return np.unique(names, return_inverse=True)[1]

    def session(self) -> np.ndarray:
        """(M,) source index of every element (the session id in multi-session worlds)."""
        return self.source.copy()

    def world(self) -> np.ndarray:
        """(M,) index into ``worlds`` of every element: sequences of one world share a position frame."""
        return self._world_of_source[self.source]

    def place_positions(self) -> np.ndarray:
        """Positions with every world moved WORLD_SEPARATION_M apart, so no distance test pairs two worlds."""
        shifted = self.positions.copy()
        shifted[:, 0] += WORLD_SEPARATION_M * self.world()
        return shifted

    def subset(self, indices: np.ndarray) -> ScanSet:
        indices = np.asarray(indices, dtype=np.int64)
        return ScanSet(
            self.sequences, self.source[indices], self.frame[indices], self.positions[indices], self.cache_dir
        )

    def cache_path(self, i: int) -> Path | None:
        if self.cache_dir is None:
            return None
        return self.cache_dir / self._keys[int(self.source[i])] / f"{int(self.frame[i]):06d}.npz"

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """(points (N, 3) float32, intensity (N,) float32 or None) of element i, from the cache when there."""
        path = self.cache_path(i)
        if path is not None and path.exists():
            try:
                with np.load(path) as data:
                    intensity = data["intensity"] if "intensity" in data.files else None
                    return data["points"], intensity
            except (OSError, ValueError, KeyError) as err:
                raise DataError(f"unreadable cached scan ({err}); delete it to re-read", path=path) from err
        frame = self.sequences[int(self.source[i])][int(self.frame[i])]
        points = np.asarray(frame.points, dtype=np.float32)
        intensity = None if frame.intensity is None else np.asarray(frame.intensity, dtype=np.float32)
        if path is not None:
            _write_cached_scan(path, points, intensity)
        return points, intensity

    def cached(self) -> CachedScans:
        """The elements as `CachedScans` (every one must be in the cache: call ``fill_cache`` first)."""
        paths = [self.cache_path(i) for i in range(len(self))]
        if any(path is None or not path.exists() for path in paths):
            raise DataError("not every scan of the set is cached: fill the cache first")
        return CachedScans(paths, [self.sensor(i) for i in range(len(self))], self.frame.copy())

    def fill_cache(
        self, progress: Callable[[int], None] | None = None, workers: int = 1, reserve_bytes: int = 0
    ) -> None:
        """Read (render) every element not cached yet; ``progress(n)`` after every n elements.

        With ``workers`` > 1 and sequences that carry a ``uri``, whole sequences go to worker processes that
        reopen them (a simulator builds its world once per sequence), so rendering uses every core.

        Nothing is read when the missing scans (`estimated_cache_bytes`) would leave less than
        ``reserve_bytes`` free on the cache's disk: an `OutputFolderError` says so before the disk fills up, since a
        full disk takes down every other program writing to it, not only this one.
        """
        missing: dict[int, list[int]] = {}
        for i in range(len(self)):
            path = self.cache_path(i)
            if path is None or not path.exists():
                missing.setdefault(int(self.source[i]), []).append(i)
            elif progress is not None:
                progress(1)
        if self.cache_dir is not None and missing:
            elements = [i for group in missing.values() for i in group]
            check_room(
                self.cache_dir,
                self.estimated_cache_bytes(elements),
                f"{len(elements)} more scans to cache",
                reserve_bytes,
                "free some space (folders of older renderings of the same worlds may be left there), point "
                "data.cache_dir to a larger disk, or lower data.cache_reserve_gb",
            )
        reopenable = all(getattr(self.sequences[k], "uri", None) for k in missing)
        if workers <= 1 or len(missing) <= 1 or not reopenable:
            for elements in missing.values():
                for i in elements:
                    self.scan(i)
                    if progress is not None:
                        progress(1)
            return
        import multiprocessing

        jobs = [
            (self.sequences[k].uri, [int(self.frame[i]) for i in elements], [self.cache_path(i) for i in elements])
            for k, elements in missing.items()
        ]
        context = multiprocessing.get_context("spawn")
        # The renderers end with this process, however it ends (odometry.base.processes).
        with context.Pool(min(workers, len(jobs)), tie_to_parent, (lifeline(context), True)) as pool:
            for done in pool.imap_unordered(_cache_sequence_frames, jobs):
                if progress is not None:
                    progress(done)

    def estimated_cache_bytes(self, elements: Sequence[int]) -> int:
        """Disk space the cached scans of ``elements`` take: per sensor, the mean size of the files of that
        sensor already cached (up to `SIZE_SAMPLE` of them), else a file of every ray returning."""
        sizes: dict[str, list[int]] = {}
        for i in range(len(self)):
            sample = sizes.setdefault(self.sensor(i).name, [])
            path = self.cache_path(i)
            if len(sample) < SIZE_SAMPLE and path is not None and path.exists():
                sample.append(path.stat().st_size)
        total = 0.0
        for i in elements:
            sensor = self.sensor(i)
            sample = sizes.get(sensor.name)
            total += np.mean(sample) if sample else NPZ_HEADER_BYTES + BYTES_PER_POINT * sensor.beams * sensor.columns
        return int(total)


#: Cached files per sensor whose sizes `ScanSet.estimated_cache_bytes` averages.
SIZE_SAMPLE = 64
#: A cached point: float32 x, y, z and intensity.
BYTES_PER_POINT = 16
#: What an ``.npz`` of two arrays adds to them (zip and npy headers).
NPZ_HEADER_BYTES = 512


def _cache_sequence_frames(job: tuple[str, list[int], list[Path]]) -> int:
    """Worker of ``ScanSet.fill_cache``: reopen one sequence by its URI and cache the given frames."""
    from odometry.datasets import open_sequence

    uri, frames, paths = job
    sequence = open_sequence(uri)
    one = ScanSet([sequence], np.zeros(len(frames), np.int64), np.asarray(frames), np.zeros((len(frames), 2)), None)
    for i, path in enumerate(paths):
        _write_cached_scan(path, *one.scan(i))
    return len(paths)


def _write_cached_scan(path: Path, points: np.ndarray, intensity: np.ndarray | None) -> None:
    arrays = {"points": points} if intensity is None else {"points": points, "intensity": intensity}
    with atomic_write(path, "wb") as handle:
        np.savez(handle, **arrays)


@dataclass
class CachedScans:
    """The cached scans of a `ScanSet` as plain data (paths, sensors, frames): what a batching worker process
    needs, without the sequences (a simulator's world) themselves."""

    paths: list[Path]
    sensors: list[SensorProfile]
    frame: np.ndarray

    def __len__(self) -> int:
        return len(self.paths)

    def sensor(self, i: int) -> SensorProfile:
        return self.sensors[i]

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        try:
            with np.load(self.paths[i]) as data:
                return data["points"], data["intensity"] if "intensity" in data.files else None
        except (OSError, ValueError, KeyError) as err:
            raise DataError(f"unreadable cached scan ({err}); delete it to re-read", path=self.paths[i]) from err


#: Different simulated worlds reuse the same coordinates; their elements are kept this far apart.
WORLD_SEPARATION_M = 1e7


def world_key(sequence) -> str:
    """Which position frame a sequence lives in: each simulator scenario + seed is its own world; every
    other sequence is taken to share one global frame (UTM or a dataset's map frame)."""
    uri = getattr(sequence, "uri", "") or ""
    if not uri.startswith("sim:"):
        return "global"
    from urllib.parse import parse_qs, urlsplit

    parts = urlsplit(uri.replace("sim:", "sim://", 1))
    seed = parse_qs(parts.query).get("seed", ["1"])[0]
    return f"sim:{parts.netloc or parts.path.strip('/')}?seed={seed}"


def _sequence_key(sequence) -> str:
    # The cache folder of a sequence: its URI (which fixes seed, sensor, session...) when it has one.
    ident = getattr(sequence, "uri", "") or f"{getattr(sequence, 'name', 'sequence')}-{len(sequence)}"
    if getattr(sequence, "render_version", None) is not None:  # a simulator's scans change with its version
        ident += f"#render{sequence.render_version}"
    digest = hashlib.sha1(ident.encode()).hexdigest()[:12]
    safe = "".join(c if c.isalnum() else "_" for c in getattr(sequence, "name", "seq"))[:40]
    return f"{safe}-{digest}"


def spaced_frames(positions: np.ndarray, min_spacing: float) -> np.ndarray:
    """Indices of frames kept when walking the trajectory and keeping one every ``min_spacing`` metres."""
    if min_spacing <= 0:
        return np.arange(len(positions))
    kept = [0]
    for i in range(1, len(positions)):
        if np.linalg.norm(positions[i] - positions[kept[-1]]) >= min_spacing:
            kept.append(i)
    return np.asarray(kept, dtype=np.int64)


def scan_set(sequences: Sequence, min_spacing: float = 0.0, cache_dir: str | os.PathLike | None = None) -> ScanSet:
    """All frames of ``sequences`` (spatially subsampled to one every ``min_spacing`` metres)."""
    source, frame, positions = [], [], []
    for k, seq in enumerate(sequences):
        xy = sequence_positions(seq)
        kept = spaced_frames(xy, min_spacing)
        source.append(np.full(len(kept), k, dtype=np.int64))
        frame.append(kept)
        positions.append(xy[kept])
    if not source:
        raise DataError("no sequence given to build a scan set from")
    cache = None if cache_dir is None else Path(cache_dir).expanduser()
    return ScanSet(list(sequences), np.concatenate(source), np.concatenate(frame), np.concatenate(positions), cache)


@dataclass
class VoxelBatcher:
    """Turns elements of a `ScanSet` into voxels, augmented or not, with per-element seeds.

    The randomness of element j of a batch comes from ``default_rng([seed, epoch, step, j])`` alone, so the
    result does not depend on worker counts or on where a resumed run restarts.
    """

    scans: ScanSet
    preprocess: PreprocessConfig
    augmenter: Augmenter | None = None

    def voxels(self, i: int, rng: np.random.Generator | None = None, transform: np.ndarray | None = None) -> Voxels:
        points, intensity = self.scans.scan(i)
        sensor = self.scans.sensor(i)
        config = self.preprocess
        if rng is not None and config.shuffle_seed is not None:
            config = _with_shuffle(config, int(rng.integers(2**31)))
        augment = self.augmenter is not None and rng is not None and self.augmenter.config.enabled
        frame = int(self.scans.frame[i])
        try:
            if augment and self.augmenter.config.space == "cartesian":
                points = points.astype(np.float64)
                augmented = self._augment(points, intensity, rng, transform)
                try:
                    prepared = prepare_points(*augmented, sensor, config, frame=frame)
                except EmptyScanError:
                    # The erased block (up to a third of the cloud's extent) held every point in range, the
                    # sensor's surroundings included: this element keeps the batch's transform, not its own ones.
                    prepared = prepare_points(points @ transform, intensity, sensor, config, frame=frame)
            else:
                prepared = prepare_points(points, intensity, sensor, config, frame=frame)
        except EmptyScanError as error:  # name the sequence too: a training set holds many
            sequence = self.scans.sequences[int(self.scans.source[i])]
            where = getattr(sequence, "uri", "") or getattr(sequence, "name", "a training sequence")
            raise EmptyScanError(error.reason, path=where, frame=frame) from error
        if augment and self.augmenter.config.space == "spherical":
            prepared.coordinates, prepared.features = self._augment(
                prepared.coordinates, prepared.features, rng, transform
            )
        return config.voxelize(prepared, sensor)

    def _augment(self, coords, features, rng, transform):
        if features is None:
            features = np.ones(len(coords), dtype=np.float32)
        coords, features = self.augmenter.element(coords, features, rng)
        return coords @ transform, features

    def batch(self, indices: Iterable[int], seed: Sequence[int] | None = None, offset: int = 0) -> list[Voxels]:
        """Voxels of the elements; with ``seed`` (e.g. [seed, epoch, step]) shuffled and augmented, else plain.

        ``offset`` is the position of ``indices[0]`` in the global batch (a DDP rank's share starts there), so
        element j of the global batch gets the same randomness whichever rank voxelises it.
        """
        indices = list(indices)
        if seed is None:
            return [self.voxels(i) for i in indices]
        transform = None
        if self.augmenter is not None:
            transform = self.augmenter.batch_transform(np.random.default_rng([*seed, 2**31 - 1]))
        return [self.voxels(i, np.random.default_rng([*seed, offset + j]), transform) for j, i in enumerate(indices)]


class BatchPrefetcher:
    """Voxelises upcoming batches in worker processes while the current step trains.

    ``jobs`` are ``VoxelBatcher.batch`` arguments (indices, seed, offset); ``batches(jobs)`` yields their voxels
    in order, with up to ``depth`` jobs in flight. The workers run the same code on the same seeds, so the
    voxels are those of the in-process batcher, bit for bit.
    """

    def __init__(self, batcher: VoxelBatcher, workers: int, depth: int = 2):
        import multiprocessing

        portable = VoxelBatcher(batcher.scans.cached(), batcher.preprocess, batcher.augmenter)
        context = multiprocessing.get_context("spawn")
        # The loaders end with this process, however it ends (odometry.base.processes).
        self._pool = context.Pool(workers, initializer=_set_worker_batcher, initargs=(portable, lifeline(context)))
        self.depth = max(depth, workers)

    def batches(self, jobs: Sequence[tuple[Sequence[int], Sequence[int], int]]) -> Iterator[list[Voxels]]:
        pending: list = []
        for job in jobs:
            pending.append(self._pool.apply_async(_worker_batch, job))
            if len(pending) > self.depth:
                yield pending.pop(0).get()
        while pending:
            yield pending.pop(0).get()

    def close(self) -> None:
        self._pool.terminate()
        self._pool.join()

    def __enter__(self) -> BatchPrefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_worker_batcher: VoxelBatcher | None = None


def _set_worker_batcher(batcher: VoxelBatcher, line: Lifeline) -> None:
    tie_to_parent(line, pool_worker=True)
    torch.set_num_threads(1)  # the workers are the loader's parallelism; torch's pool would only spin beside them
    global _worker_batcher
    _worker_batcher = batcher


def _worker_batch(indices: Sequence[int], seed: Sequence[int], offset: int) -> list[Voxels]:
    return _worker_batcher.batch(indices, seed=seed, offset=offset)


def _with_shuffle(config: PreprocessConfig, seed: int) -> PreprocessConfig:
    return replace(config, shuffle_seed=seed)


def collate(voxels: Sequence[Voxels], device: str | torch.device = "cpu"):
    """Batch voxel sets into one `loopclosure.sparse.SparseTensor` (batch index prepended, like ME)."""
    from loopclosure import sparse as ME

    coordinates = ME.batched_coordinates([v.coordinates for v in voxels], dtype=torch.int32)
    features = torch.from_numpy(np.concatenate([v.features for v in voxels], axis=0))
    return ME.SparseTensor(features.to(device), coordinates.to(device))


def chunked(items: Sequence, size: int) -> list:
    return [items[i : i + size] for i in range(0, len(items), size)]
