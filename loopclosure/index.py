"""A kNN index over the retrieval keys of keyframes, with an exclusion window for recent keyframes.

Exact brute force (numpy, float64, ties broken by id) is the default: a map of a few thousand keyframes
searches in well under a millisecond and the result is deterministic. ``backend="faiss"`` uses an exact faiss
``IndexFlatL2``/``IndexFlatIP`` inside an ``IndexIDMap2`` for large maps; it returns the same neighbours up to
float32 rounding.

Each entry stores its stamp and travelled distance so that a query can exclude the keyframes just behind it
(a loop with the previous keyframe is odometry, not a revisit).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from odometry.base.errors import ConfigError, DataError

METRICS = ("l2", "cosine")
BACKENDS = ("exact", "faiss")


@dataclass(frozen=True)
class Exclusion:
    """Which entries a query may not return.

    An entry is excluded when it is recent in time (``stamp - entry_stamp < window_s``, only when both stamps
    are finite) or recent in travel (``travelled - entry_travelled < window_m``), or when ``predicate(ids)``
    marks it True.
    """

    stamp: float = np.nan
    travelled: float = np.nan
    window_s: float = 0.0
    window_m: float = 0.0
    predicate: Callable[[np.ndarray], np.ndarray] | None = None


class DescriptorIndex:
    """Retrieval keys of keyframes, searched by Euclidean (``"l2"``) or cosine (``"cosine"``) distance."""

    def __init__(self, dim: int, metric: str = "l2", backend: str = "exact"):
        if metric not in METRICS:
            raise ConfigError(f"unknown index metric {metric!r}; use one of {METRICS}")
        if backend not in BACKENDS:
            raise ConfigError(f"unknown index backend {backend!r}; use one of {BACKENDS}")
        self.dim, self.metric, self.backend = int(dim), metric, backend
        self._size = 0
        # Buffers grow by doubling so that adding a keyframe is amortised O(dim), not a full copy.
        self._keys_buf = np.zeros((16, self.dim))
        self._ids_buf = np.zeros(16, dtype=np.int64)
        self._stamps_buf = np.zeros(16)
        self._travelled_buf = np.zeros(16)
        self._faiss = self._make_faiss() if backend == "faiss" else None

    def __len__(self) -> int:
        return self._size

    @property
    def _keys(self) -> np.ndarray:
        return self._keys_buf[: self._size]

    @property
    def _ids(self) -> np.ndarray:
        return self._ids_buf[: self._size]

    @property
    def _stamps(self) -> np.ndarray:
        return self._stamps_buf[: self._size]

    @property
    def _travelled(self) -> np.ndarray:
        return self._travelled_buf[: self._size]

    @property
    def ids(self) -> np.ndarray:
        return self._ids.copy()

    def add(self, id: int, key: np.ndarray, stamp: float = np.nan, travelled: float = np.nan) -> None:
        key = self._prepare(np.asarray(key, dtype=np.float64).reshape(-1))
        if key.shape[0] != self.dim:
            raise DataError(f"retrieval key of keyframe {id} has {key.shape[0]} values, the index holds {self.dim}")
        if not np.all(np.isfinite(key)):
            raise DataError(f"retrieval key of keyframe {id} holds NaN or infinite values")
        if np.any(self._ids == id):
            raise DataError(f"keyframe {id} is already in the index")
        if self._size == len(self._ids_buf):
            self._grow()
        n = self._size
        self._keys_buf[n], self._ids_buf[n] = key, id
        self._stamps_buf[n], self._travelled_buf[n] = stamp, travelled
        self._size += 1
        if self._faiss is not None:
            self._faiss.add_with_ids(key[None].astype(np.float32), np.array([id], dtype=np.int64))

    def remove(self, id: int) -> None:
        keep = self._ids != id
        count = int(keep.sum())
        for buf in (self._keys_buf, self._ids_buf, self._stamps_buf, self._travelled_buf):
            buf[:count] = buf[: self._size][keep]
        self._size = count
        if self._faiss is not None:
            self._faiss.remove_ids(np.array([id], dtype=np.int64))

    def search(self, key: np.ndarray, k: int, exclusion: Exclusion | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest allowed entries: (ids, distances), nearest first, ties by ascending id."""
        if len(self) == 0 or k <= 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        query = self._prepare(np.asarray(key, dtype=np.float64).reshape(-1))
        allowed = self._allowed(exclusion)
        if not allowed.any():
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        if self._faiss is None:
            return self._search_exact(query, k, allowed)
        return self._search_faiss(query, k, allowed)

    def _allowed(self, exclusion: Exclusion | None) -> np.ndarray:
        allowed = np.ones(len(self), dtype=bool)
        if exclusion is None:
            return allowed
        if exclusion.window_s > 0 and np.isfinite(exclusion.stamp):
            recent = (exclusion.stamp - self._stamps) < exclusion.window_s
            allowed &= ~(recent & np.isfinite(self._stamps))
        if exclusion.window_m > 0 and np.isfinite(exclusion.travelled):
            recent = (exclusion.travelled - self._travelled) < exclusion.window_m
            allowed &= ~(recent & np.isfinite(self._travelled))
        if exclusion.predicate is not None:
            allowed &= ~np.asarray(exclusion.predicate(self._ids.copy()), dtype=bool)
        return allowed

    def _distances(self, query: np.ndarray, keys: np.ndarray) -> np.ndarray:
        if self.metric == "cosine":
            # keys are unit vectors (see _prepare), so 1 - dot is the cosine distance
            return 1.0 - keys @ query
        return np.linalg.norm(keys - query[None], axis=1)

    def _search_exact(self, query: np.ndarray, k: int, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ids, dist = self._ids[allowed], self._distances(query, self._keys[allowed])
        order = np.lexsort((ids, dist))[:k]
        return ids[order], dist[order]

    def _search_faiss(self, query: np.ndarray, k: int, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The excluded entries can take at most (number excluded) of the nearest slots, so asking for that many
        # more always leaves the k nearest allowed ones in the answer.
        wanted = min(len(self), k + int((~allowed).sum()))
        raw, found = self._faiss.search(query[None].astype(np.float32), wanted)
        found, raw = found[0], raw[0].astype(np.float64)
        valid = found >= 0
        found, raw = found[valid], raw[valid]
        allowed_ids = set(self._ids[allowed].tolist())
        keep = np.array([i in allowed_ids for i in found.tolist()], dtype=bool)
        found, raw = found[keep], raw[keep]
        dist = 1.0 - raw if self.metric == "cosine" else np.sqrt(np.maximum(raw, 0.0))
        order = np.lexsort((found, dist))[:k]
        return found[order], dist[order]

    def _grow(self) -> None:
        capacity = 2 * len(self._ids_buf)
        self._keys_buf = np.resize(self._keys_buf, (capacity, self.dim))
        self._ids_buf = np.resize(self._ids_buf, capacity)
        self._stamps_buf = np.resize(self._stamps_buf, capacity)
        self._travelled_buf = np.resize(self._travelled_buf, capacity)

    def _prepare(self, key: np.ndarray) -> np.ndarray:
        if self.metric != "cosine":
            return key
        norm = np.linalg.norm(key)
        return key / norm if norm > 0 else key

    def _make_faiss(self):
        try:
            import faiss
        except ImportError as err:  # faiss is an optional extra
            raise ConfigError("index backend 'faiss' needs faiss-cpu: pip install 'loopclosure[faiss]'") from err
        flat = faiss.IndexFlatIP(self.dim) if self.metric == "cosine" else faiss.IndexFlatL2(self.dim)
        return faiss.IndexIDMap2(flat)
