"""Processes and signals of a long run: children that end with their parent, and SIGTERM / SIGHUP that stop a
run the way Ctrl-C does.

A child process (the odometry process, the read-ahead workers, the cache renderers, the training loaders) calls
`tie_to_parent` first with the `Lifeline` its parent made for it (which also runs its numpy BLAS on one thread,
`one_blas_thread`). From then on it ends when its parent ends, however the parent ends (SIGKILL and the
out-of-memory killer included): on Linux the kernel kills it (``PR_SET_PDEATHSIG``); where that
is not available a thread of the child watches a pipe whose only writer is the parent and ends the child at
end-of-file (the kernel closes the writer when the parent dies). A child ignores SIGINT, SIGTERM and SIGHUP,
which reach the whole process group from a terminal or a service manager: its parent handles them and tells it
to stop (a pool worker lets SIGTERM end it: its pool stops it that way).

In the parent, `stop_on_signals` makes SIGTERM and SIGHUP raise `StopRequested` (a ``KeyboardInterrupt``), so
that a run stopped by ``kill``, ``docker stop`` or a closed terminal keeps its work exactly as after Ctrl-C;
`deferring_stops` lets a block that writes the outputs finish before such a stop takes effect.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection

#: Signals that stop a run like Ctrl-C (those this platform has).
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))

#: Tie children with the kernel's parent-death signal where the platform has it (Linux); False: the pipe only.
USE_PRCTL = True

#: Exit status of a child that ended because its parent had died.
ORPHAN_EXIT_CODE = 70

_PR_SET_PDEATHSIG = 1


class StopRequested(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived: the run stops as after Ctrl-C (the outputs of the finished frames are
    written). ``signal_name`` says which."""

    def __init__(self, signum: int):
        self.signal_name = signal.Signals(signum).name
        super().__init__(self.signal_name)


def stopped_by(err: BaseException) -> str:
    """What stopped a run, as summary.json says it: the signal's name, or ``"error"``."""
    if isinstance(err, StopRequested):
        return err.signal_name
    return "SIGINT" if isinstance(err, KeyboardInterrupt) else "error"


def _raise_stop(signum: int, frame) -> None:
    raise StopRequested(signum)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise `StopRequested` in the main thread; the handlers before are
    restored after. A signal whose handler the application set itself, or a block outside the main thread
    (Python delivers signals only there), is left alone."""
    if not _in_main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_stop) for s in STOP_SIGNALS if signal.getsignal(s) == signal.SIG_DFL}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextmanager
def deferring_stops() -> Iterator[None]:
    """A block that a stop (Ctrl-C, or a signal of `stop_on_signals`) does not cut short, such as writing the
    outputs of a run: the stop is raised when the block ends. A second Ctrl-C interrupts the block at once."""
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum: int, frame) -> None:
        if pending and signum == signal.SIGINT:
            raise KeyboardInterrupt
        pending.append(signum)

    ours = (signal.default_int_handler, _raise_stop)
    held = [s for s in (signal.SIGINT, *STOP_SIGNALS) if signal.getsignal(s) in ours]
    previous = {s: signal.signal(s, hold) for s in held}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if pending:
        raise KeyboardInterrupt if pending[0] == signal.SIGINT else StopRequested(pending[0])


@dataclass
class Lifeline:
    """What a child needs to end with its parent (made by `lifeline`, passed to `tie_to_parent`).

    Attributes:
        parent_pid: the parent's process id.
        reader: the reading end of the parent's lifeline pipe.
        writer: the parent's writing end, which a forked child inherits and must close (None for a spawned
            child, which does not inherit it).
    """

    parent_pid: int
    reader: Connection
    writer: Connection | None


_pipe: tuple[int, Connection, Connection] | None = None


def lifeline(context=None) -> Lifeline:
    """This process's `Lifeline` for a child started with the multiprocessing ``context`` (default: the
    default context). One pipe per process serves all its children; only this process keeps its writer."""
    global _pipe
    if _pipe is None or _pipe[0] != os.getpid():  # none yet, or the one inherited from the process we forked from
        reader, writer = multiprocessing.Pipe(duplex=False)
        _pipe = (os.getpid(), reader, writer)
    _, reader, writer = _pipe
    forked = (context or multiprocessing).get_start_method() == "fork"
    return Lifeline(os.getpid(), reader, writer if forked else None)


def tie_to_parent(line: Lifeline, pool_worker: bool = False) -> None:
    """Called first in a child: end when the parent ends, however it ends; leave Ctrl-C, SIGTERM and SIGHUP to
    the parent (see the module docstring); numpy's BLAS on one thread (`one_blas_thread`).

    ``pool_worker``: a worker of a ``multiprocessing`` pool keeps SIGTERM's default action, because the pool
    ends its workers with SIGTERM (``Pool.terminate`` holds the task queue's lock until they are gone, so a
    worker that ignored it would hang its parent); such a worker keeps no work of its own to save.
    """
    ignored = (signal.SIGINT, *(s for s in STOP_SIGNALS if not (pool_worker and s == signal.SIGTERM)))
    for signum in ignored:
        signal.signal(signum, signal.SIG_IGN)
    if line.writer is not None:
        line.writer.close()
    if not (USE_PRCTL and _kernel_parent_death_signal()):
        threading.Thread(target=_end_at_end_of_file, args=(line.reader,), name="lifeline", daemon=True).start()
    if os.getppid() != line.parent_pid:  # the parent died before the tie was made
        os._exit(ORPHAN_EXIT_CODE)
    one_blas_thread()


def one_blas_thread() -> None:
    """Run numpy's BLAS on one thread in this process (a child: one unit of work beside its parent and siblings).

    OpenBLAS otherwise starts a thread per CPU for a product with enough rows, such as the training
    augmentation's (N, 3) @ (3, 3), and keeps them spinning between products: a training loader took 26.9 ms of
    CPU per scan for 13.9 ms of wall time (13.1 ms of CPU on one thread, for the same wall time and the same bits),
    and the spinning thread took its core from the training step beside it.
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")


def _kernel_parent_death_signal() -> bool:
    """Ask Linux to SIGKILL this process when its parent dies; False where that cannot be had."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _end_at_end_of_file(reader: Connection) -> None:
    try:
        reader.recv_bytes()  # nothing is ever sent: this returns only at end-of-file, when the parent has died
    except (EOFError, OSError):
        pass
    os._exit(ORPHAN_EXIT_CODE)


# glibc's mallopt parameters, and the bounds its own dynamic thresholds reach on 64-bit systems
# (DEFAULT_MMAP_THRESHOLD_MAX, and twice it for trimming).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_BYTES = 32 << 20
_TRIM_THRESHOLD_BYTES = 64 << 20
_freed_memory_kept: bool | None = None


def keep_freed_memory() -> bool:
    """Let the C library keep up to 64 MB of freed heap for the next allocations instead of returning it at once.

    Preprocessing a scan allocates and frees about 15 MB of arrays; with glibc's starting thresholds each of
    them comes from fresh pages, and on a 124k-point HDL-64E scan the page faults took longer than the
    arithmetic (13.4 -> 6.5 ms per scan, 36 -> 28 ms per descriptor). The values set are the bounds glibc's
    own thresholds grow to; the process holds at most 64 MB more than it uses. Process-wide, set once (the
    first preprocessing does); False where the C library has no ``mallopt`` (not glibc).
    """
    global _freed_memory_kept
    if _freed_memory_kept is None:
        try:
            mallopt = ctypes.CDLL(None).mallopt
            _freed_memory_kept = bool(
                mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES) and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES)
            )
        except (OSError, AttributeError):
            _freed_memory_kept = False
    return _freed_memory_kept
