"""A drive down a street of box buildings (the world of `_loop_world`), as scans KISS-ICP registers: fast to
make, no simulator. `street_scans` gives the scans, `write_street` a folder of them, `StreetSequence` a
sequence that can fail or be interrupted at chosen frames."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from _loop_world import GROUND_Z_OFFSET, world

from odometry.base.sensors import get_sensor
from odometry.frame import Frame, Sequence, make_frame

STEP_M = 0.4  # metres between frames, at 10 Hz


@lru_cache(maxsize=1)
def street_scans(count: int = 60) -> tuple[np.ndarray, ...]:
    """(N, 3) float32 scans in the sensor frame, ``STEP_M`` apart along the street."""
    points = world(seed=3, side=200.0, boxes=160)
    points = points[np.argsort(points[:, 0])]
    rng = np.random.default_rng(1)
    scans = []
    for k in range(count):
        x = STEP_M * k
        lo, hi = np.searchsorted(points[:, 0], [x - 25, x + 25])
        local = points[lo:hi] - [x, 0.0, 0.0]
        reach = np.hypot(local[:, 0], local[:, 1])
        ground = local[:, 2] < 0.1 - GROUND_Z_OFFSET
        near = local[(reach < 25) & (~ground | (reach < 12))]
        scans.append((near + rng.normal(0, 0.02, near.shape)).astype(np.float32))
    return tuple(scans)


def write_street(folder: Path, frames: int, unique: int = 60) -> Path:
    """A folder of ``frames`` .npy scans: the street driven forth and back (``unique`` scans, linked in drive
    order, so a long drive costs no more to make than a short one)."""
    store = folder / "unique"
    store.mkdir(parents=True)
    for k, scan in enumerate(street_scans(unique)):
        np.save(store / f"{k:03d}.npy", scan)
    scans = folder / "scans"
    scans.mkdir()
    period = 2 * (unique - 1)
    for frame in range(frames):
        k = frame % period
        (scans / f"{frame:06d}.npy").symlink_to(store / f"{k if k < unique else period - k:03d}.npy")
    return scans


class StreetSequence(Sequence):
    """The street as a sequence; ``failures`` maps a frame index to what reading it raises."""

    def __init__(self, count: int = 40, failures: dict | None = None, stamps: np.ndarray | None = None):
        self.count, self.failures = count, dict(failures or {})
        self.name, self.uri, self.sensor = "street", "street:test", get_sensor("generic")
        self._stamps = np.arange(count) / 10.0 if stamps is None else np.asarray(stamps, dtype=np.float64)
        self.reads: list[int] = []

    def __len__(self) -> int:
        return self.count

    @property
    def stamps(self) -> np.ndarray:
        return self._stamps

    def _load(self, index: int) -> Frame:
        self.reads.append(index)
        if index in self.failures:
            raise self.failures[index]
        return make_frame(street_scans()[index % 60], stamp=float(self._stamps[index]), index=index)
