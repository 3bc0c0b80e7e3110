"""Training tuples from positions: who is a positive and who is a (non-)negative of whom (spec C.6).

A positive of element i is any other element within ``positive_radius`` metres (2-D, northing/easting like
the authors' KD-tree); its non-negatives are every element within ``non_negative_radius`` (itself included),
and all the others are negatives. With ``groups`` (e.g. the LiDAR model of each scan), positives are only
pairs of one group; near pairs of different groups are neither positives nor negatives. Elements in the
held-out test regions are removed, and so are those in a buffer around each region, so training never sees
(or comes close to) a test place.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
from scipy.spatial import cKDTree

from odometry.base.errors import ConfigError, DataError


class HasPositions(Protocol):
    """Any sequence with ``positions`` (M, 3) or ``gt_poses`` (M, 4, 4), e.g. `odometry.frame.Sequence`."""

    name: str

    @property
    def positions(self) -> np.ndarray | None: ...


def sequence_positions(sequence: HasPositions) -> np.ndarray:
    """(M, 2) planar positions of a sequence's frames (its `positions`, else the translations of `gt_poses`)."""
    positions = getattr(sequence, "positions", None)
    if positions is None and getattr(sequence, "gt_poses", None) is not None:
        positions = np.asarray(sequence.gt_poses)[:, :3, 3]
    if positions is None:
        raise DataError("sequence has neither positions nor ground-truth poses", path=getattr(sequence, "uri", None))
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] < 2 or not np.isfinite(positions[:, :2]).all():
        raise DataError(f"positions must be finite (M, 2+), got shape {positions.shape}", path=sequence.name)
    return positions[:, :2].copy()


@dataclass(frozen=True)
class TestRegion:
    """An axis-aligned rectangle of held-out places: x in [x_min, x_max], y in [y_min, y_max] (metres)."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float

    def __post_init__(self) -> None:
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise ConfigError(f"empty test region {self}")

    @classmethod
    def square(cls, x_min: float, y_min: float, size: float) -> TestRegion:
        """A square from its bottom-left corner, the form the USyd regions are given in."""
        return cls(x_min, y_min, x_min + size, y_min + size)

    @classmethod
    def box(cls, x: float, y: float, half_width: float) -> TestRegion:
        """A square of +-half_width around a centre, the Oxford / NCLT / ARVC form."""
        return cls(x - half_width, y - half_width, x + half_width, y + half_width)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """(M,) Euclidean distance of each point to the rectangle (0 inside)."""
        dx = np.maximum(np.maximum(self.x_min - xy[:, 0], xy[:, 0] - self.x_max), 0.0)
        dy = np.maximum(np.maximum(self.y_min - xy[:, 1], xy[:, 1] - self.y_max), 0.0)
        return np.hypot(dx, dy)


@dataclass
class RegionSplit:
    """Indices of the elements used for training, for testing, and dropped in the buffer between them."""

    train: np.ndarray
    test: np.ndarray
    dropped: np.ndarray


def split_test_regions(positions: np.ndarray, regions: list[TestRegion], buffer: float = 10.0) -> RegionSplit:
    """Split elements into test (inside a region), dropped (within ``buffer`` outside one) and train (the rest)."""
    if buffer < 0:
        raise ConfigError(f"test-region buffer must be >= 0, got {buffer}")
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    if not regions:
        everyone = np.arange(len(xy))
        return RegionSplit(train=everyone, test=everyone[:0], dropped=everyone[:0])
    distance = np.min([region.distance(xy) for region in regions], axis=0)
    inside = distance == 0.0
    near = ~inside & (distance <= buffer)
    return RegionSplit(train=np.flatnonzero(~inside & ~near), test=np.flatnonzero(inside), dropped=np.flatnonzero(near))


@dataclass
class TrainingTuples:
    """Positives and non-negatives of every element, as sorted index arrays (C.6's TrainingTuple fields).

    ``positives[i]`` excludes i itself; ``non_negatives[i]`` includes it (so an anchor is neither a positive
    nor a negative of itself).
    """

    positions: np.ndarray
    positive_radius: float
    non_negative_radius: float
    positives: list[np.ndarray] = field(repr=False)
    non_negatives: list[np.ndarray] = field(repr=False)
    groups: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.positions)

    def masks(self, batch: np.ndarray | list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Boolean (n, n) positive and negative masks of the elements of a batch, all pairs included."""
        batch = np.asarray(batch, dtype=np.int64)
        xy = self.positions[batch]
        distance = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
        same = batch[:, None] == batch[None, :]
        positives = (distance <= self.positive_radius) & ~same
        if self.groups is not None:
            positives &= self.groups[batch][:, None] == self.groups[batch][None, :]
        negatives = distance > self.non_negative_radius
        return torch.from_numpy(positives), torch.from_numpy(negatives)


def build_tuples(
    positions: np.ndarray,
    positive_radius: float = 10.0,
    non_negative_radius: float = 25.0,
    groups: np.ndarray | None = None,
) -> TrainingTuples:
    """Positives (within ``positive_radius``, of the same group when ``groups`` is given) and non-negatives
    (within ``non_negative_radius``, any group) by KD-tree."""
    if not 0 < positive_radius <= non_negative_radius:
        raise ConfigError(
            f"need 0 < positive_radius <= non_negative_radius, got {positive_radius} and {non_negative_radius}"
        )
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    tree = cKDTree(xy)
    near = tree.query_ball_point(xy, r=positive_radius)
    far = tree.query_ball_point(xy, r=non_negative_radius)
    positives = [np.setdiff1d(np.asarray(ids, dtype=np.int64), [i]) for i, ids in enumerate(near)]
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != (len(xy),):
            raise ConfigError(f"groups must have one label per element: {groups.shape} for {len(xy)} elements")
        positives = [ids[groups[ids] == groups[i]] for i, ids in enumerate(positives)]
    non_negatives = [np.sort(np.asarray(ids, dtype=np.int64)) for ids in far]
    return TrainingTuples(xy, float(positive_radius), float(non_negative_radius), positives, non_negatives, groups)
