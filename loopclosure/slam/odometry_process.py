"""The front end's steps of a run: KISS-ICP in this process, or in its own process a few frames ahead.

KISS-ICP holds the GIL while it registers a scan, so a thread would not overlap it with the loop closer; a
process does, and gives the same steps (the front end never hears from the back end).
"""

from __future__ import annotations

import math
import pickle
import queue
import signal
import time
import warnings
from collections.abc import Iterator
from contextlib import closing

from loopclosure.slam.config import SlamConfig
from loopclosure.slam.frames import iter_frames, process_context
from loopclosure.slam.timing import StageTimer
from odometry.base.errors import DataError, WorkerDiedError
from odometry.base.processes import lifeline, tie_to_parent
from odometry.frame import Sequence
from odometry.frontend import Frontend, OdometryStep, SkippedFrameWarning, warn_skipped


def odometry_stream(sequence: Sequence, count: int, config: SlamConfig, timer: StageTimer) -> Iterator[OdometryStep]:
    """The steps of the first ``count`` frames, from a child process or this one (``config.odometry_process``)."""
    stream = odometry_steps_in_process if config.odometry_process else odometry_steps
    return stream(sequence, count, config, timer)


def odometry_steps(sequence: Sequence, count: int, config: SlamConfig, timer: StageTimer) -> Iterator[OdometryStep]:
    """The front end's step of each of the first ``count`` frames, in order, with KISS-ICP in this process.

    A frame the reader cannot produce is skipped (its stamp NaN where the sequence knows its stamps only frame
    by frame) or, with ``config.frame_errors`` ``"stop"``, its error ends the steps.
    """
    frontend = Frontend(sequence.sensor, config.frontend)
    workers = config.read_workers
    if workers is None:
        workers = 1 if getattr(sequence, "slow_reads", False) else 0
    with closing(iter_frames(sequence, count, workers)) as frames:
        while True:
            with timer("read"):
                item = next(frames, None)
            if item is None:
                return
            index, frame = item
            with timer("odometry"):
                if isinstance(frame, DataError):
                    if config.frame_errors == "stop":
                        raise frame
                    stamp = float(sequence.stamps[index]) if sequence.stamps_known else math.nan
                    step = frontend.skip(index, stamp, str(frame))
                else:
                    step = frontend.register(frame)
            yield step


def odometry_steps_in_process(
    sequence: Sequence, count: int, config: SlamConfig, timer: StageTimer
) -> Iterator[OdometryStep]:
    """`odometry_steps` from a child process that runs up to ``config.odometry_backlog`` frames ahead.

    KISS-ICP holds the GIL while it registers a scan, so a thread would not overlap it with the loop closer; a
    process does. The steps are the same as in-process ones (the front end never hears from the back end).
    Skipped-frame warnings are re-issued here, and the child's read / odometry times are merged into ``timer``.
    """
    context = process_context()
    messages = context.Queue(maxsize=config.odometry_backlog)
    stop = context.Event()
    child = context.Process(
        target=_odometry_child,
        args=(sequence, count, config, messages, stop, lifeline(context)),
        name="odometry",
        daemon=False,
    )
    child.start()
    try:
        while True:
            with timer("odometry_wait"):
                kind, payload = _next_message(messages, child)
            if kind == "done":
                timer.merge(payload)
                return
            if kind == "error":
                raise payload
            if payload.skipped:
                warn_skipped(payload.frame_index, payload.reason)
            yield payload
    finally:
        _stop_child(child, messages, stop)


def _odometry_child(sequence: Sequence, count: int, config: SlamConfig, messages, stop, line) -> None:
    # Ctrl-C and SIGTERM may reach the whole process group: the parent handles them and sets ``stop``.
    tie_to_parent(line)
    warnings.simplefilter("ignore", SkippedFrameWarning)
    timer = StageTimer()
    try:
        for step in odometry_steps(sequence, count, config, timer):
            if not _put(messages, ("step", step), stop):
                return
        _put(messages, ("done", timer.state()), stop)
    except BaseException as err:
        _put(messages, ("error", _picklable(err)), stop)


def _put(messages, item, stop) -> bool:
    while not stop.is_set():
        try:
            messages.put(item, timeout=0.2)
            return True
        except queue.Full:
            continue
    return False


def _picklable(err: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:
        return RuntimeError(f"{type(err).__name__}: {err}")


def _next_message(messages, child):
    while True:
        try:
            return messages.get(timeout=1.0)
        except queue.Empty:
            if not child.is_alive():
                try:  # what it sent just before it ended may still be in the pipe
                    return messages.get(timeout=1.0)
                except queue.Empty:
                    raise _ended(child.exitcode) from None


def _ended(exitcode: int | None) -> WorkerDiedError:
    """The error of an odometry process that ended without a result (it ignores stop signals: a signal that
    ended it came from elsewhere, such as the out-of-memory killer)."""
    cause = f"exit code {exitcode}"
    if exitcode is not None and exitcode < 0:
        cause = f"killed by {signal.Signals(-exitcode).name}, exit code {exitcode}"
    return WorkerDiedError(f"the odometry process ended without a result ({cause})")


def _stop_child(child, messages, stop, timeout_s: float = 30.0) -> None:
    """Tell the child to stop and wait for it, reading what it still sends (a child blocked on a full queue
    could not exit otherwise); a child still busy after ``timeout_s`` (a long render) is killed."""
    stop.set()
    deadline = time.monotonic() + timeout_s
    while child.is_alive() and time.monotonic() < deadline:
        try:
            messages.get(timeout=0.1)
        except queue.Empty:
            pass
    if child.is_alive():
        child.kill()  # it ignores SIGTERM (see odometry.base.processes)
    child.join()
