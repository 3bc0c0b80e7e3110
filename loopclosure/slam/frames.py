"""Reading a sequence's frames in order, optionally in worker processes a few frames ahead."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from multiprocessing import get_all_start_methods, get_context

from odometry.base.errors import DataError
from odometry.frame import Frame, Sequence


def process_context():
    """The multiprocessing context of the read-ahead pool and the odometry process."""
    # Fork where the platform can: spawning would re-run a caller's unguarded script.
    return get_context("fork" if "fork" in get_all_start_methods() else "spawn")


def iter_frames(sequence: Sequence, count: int, workers: int = 0) -> Iterator[tuple[int, Frame | DataError]]:
    """(index, frame) in order, or (index, error) for a frame the reader cannot produce.

    With ``workers`` > 0, frames are read in that many worker processes a few frames ahead (a simulator
    renders there while the pipeline works on the previous frame).
    """
    if workers == 0:
        for index in range(count):
            try:
                yield index, sequence[index]
            except DataError as err:
                yield index, err
        return
    ahead = 3 * workers
    with ProcessPoolExecutor(max_workers=workers, mp_context=process_context()) as pool:
        pending: dict[int, Future] = {}
        try:
            for index in range(count):
                for nxt in range(index, min(count, index + ahead + 1)):
                    if nxt not in pending:
                        pending[nxt] = pool.submit(sequence.__getitem__, nxt)
                try:
                    yield index, pending.pop(index).result()
                except DataError as err:
                    yield index, err
        finally:
            for future in pending.values():
                future.cancel()
