"""Reading a sequence's frames in order, optionally in worker processes a few frames ahead."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_all_start_methods, get_context

import numpy as np

from odometry.base.errors import DataError, WorkerDiedError
from odometry.base.pose_files import check_stamps as check_increasing
from odometry.base.processes import lifeline, tie_to_parent
from odometry.frame import Frame, Sequence, read_frame


def process_context():
    """The multiprocessing context of the read-ahead pool and the odometry process."""
    # Fork where the platform can: spawning would re-run a caller's unguarded script.
    return get_context("fork" if "fork" in get_all_start_methods() else "spawn")


def iter_frames(sequence: Sequence, count: int, workers: int = 0) -> Iterator[tuple[int, Frame | DataError]]:
    """(index, frame) in order, or (index, error) for a frame the reader cannot produce (whatever the reader
    raised, as a `DataError`: see `odometry.frame.read_frame`).

    With ``workers`` > 0, frames are read in that many worker processes a few frames ahead (a simulator
    renders there while the pipeline works on the previous frame); the workers end with this process.
    """
    if workers == 0:
        for index in range(count):
            try:
                yield index, read_frame(sequence, index)
            except DataError as err:
                yield index, err
        return
    ahead = 3 * workers
    context = process_context()
    with ProcessPoolExecutor(workers, context, initializer=tie_to_parent, initargs=(lifeline(context), True)) as pool:
        pending: dict[int, Future] = {}
        try:
            for index in range(count):
                for nxt in range(index, min(count, index + ahead + 1)):
                    if nxt not in pending:
                        pending[nxt] = pool.submit(read_frame, sequence, nxt)
                try:
                    yield index, pending.pop(index).result()
                except DataError as err:
                    yield index, err
                except BrokenProcessPool:
                    raise WorkerDiedError(
                        "a read-ahead worker ended without a result (killed, out of memory?)", frame=index
                    ) from None
        finally:
            for future in pending.values():
                future.cancel()


def fill_unknown_stamps(stamps: list[float] | np.ndarray, rate_hz: float) -> np.ndarray:
    """``stamps`` with the NaN ones (frames the reader could not produce, of a sequence whose stamps are known
    only frame by frame) interpolated by frame index between their neighbours; before the first or after the
    last known stamp, one sensor period per frame."""
    stamps = np.asarray(stamps, dtype=np.float64).copy()
    known = np.flatnonzero(np.isfinite(stamps))
    unknown = np.flatnonzero(~np.isfinite(stamps))
    if len(unknown) == 0:
        return stamps
    if len(known) == 0:
        return np.arange(len(stamps), dtype=np.float64) / rate_hz
    stamps[unknown] = np.interp(unknown, known, stamps[known])
    period = 1.0 / rate_hz
    before, after = unknown[unknown < known[0]], unknown[unknown > known[-1]]
    stamps[before] = stamps[known[0]] - (known[0] - before) * period
    stamps[after] = stamps[known[-1]] + (after - known[-1]) * period
    return stamps


def check_stamps(sequence: Sequence, count: int) -> None:
    """The first ``count`` stamps are finite and strictly increase, where the sequence knows its stamps without
    reading the frames (the readers check theirs when they open a sequence; this catches any other)."""
    if sequence.stamps_known:
        where = getattr(sequence, "uri", "") or sequence.name
        check_increasing(np.asarray(sequence.stamps)[:count], where, lambda k: f"frame {k}")


def check_registered(skipped: list[tuple[int, str]], frames: int, where: str) -> None:
    """A run whose every frame was skipped produced nothing useful: `DataError` with the first reason."""
    if frames and len(skipped) == frames:
        frame, reason = skipped[0]
        raise DataError(
            f"no frame could be registered: all {frames} were skipped (frame {frame}: {reason})", path=where
        )
