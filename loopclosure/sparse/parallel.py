"""How the engine uses threads: every BLAS call single-threaded, parallel work in fixed blocks on its own pool.

A multi-threaded BLAS chooses how to split a product by the thread count and the CPU: MKL split long
reductions between threads on an Intel Xeon and small 5-7 row products on an AMD EPYC, so the same network gave
other bits with 2 threads than with 1. Here the split never depends on threads: a product is cut into row blocks
whose sizes depend only on its shape, each block is one single-threaded BLAS call, and the blocks are shared
out between worker threads. The bits are those of the blocks, whatever the number of workers.

Inside ``engine_threads()`` torch runs with one intra-op thread and the engine's workers are as many as the
caller's ``torch.get_num_threads()`` was on entry. Workers wait on a lock, not in OpenMP's spin loop, so a
second thread costs nothing when another process holds the other core.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import torch

# Rows of a block are a multiple of this, so that every block of a contiguous float32 matrix starts 64-byte
# aligned like the matrix itself (MKL's bits may depend on alignment).
ROW_ALIGN = 16
# A block carries about this many multiply-adds: large enough that handing it to a worker (~20 us) is cheap.
BLOCK_MACS = 4_000_000
MIN_BLOCK_ROWS = 256

_CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
_lock = threading.Lock()
_local = threading.local()
_open_scopes = 0
_caller_threads = 1
_pool: ThreadPoolExecutor | None = None


@contextmanager
def engine_threads() -> Iterator[None]:
    """Run torch with one intra-op thread; the engine's workers take the caller's thread count. Re-entrant."""
    global _open_scopes, _caller_threads
    if getattr(_local, "depth", 0):
        _local.depth += 1
        try:
            yield
        finally:
            _local.depth -= 1
        return
    with _lock:
        if _open_scopes == 0:
            _caller_threads = torch.get_num_threads()
            if _caller_threads != 1:
                torch.set_num_threads(1)
        _open_scopes += 1
    _local.depth = 1
    try:
        yield
    finally:
        _local.depth = 0
        with _lock:
            _open_scopes -= 1
            if _open_scopes == 0 and _caller_threads != 1:
                torch.set_num_threads(_caller_threads)


def workers() -> int:
    """Threads the engine may use now: the caller's thread count inside a scope, else torch's; 1 inside a task
    (tasks do not fan out again: a worker waiting on the pool it belongs to would wait forever)."""
    if getattr(_local, "in_task", False):
        return 1
    return _caller_threads if getattr(_local, "depth", 0) else torch.get_num_threads()


def block_rows(rows: int, macs_per_row: int) -> int:
    """Rows per block of a product with ``macs_per_row`` multiply-adds per row; a function of the shape only."""
    wanted = max(MIN_BLOCK_ROWS, BLOCK_MACS // max(macs_per_row, 1))
    return max(min(-(-wanted // ROW_ALIGN) * ROW_ALIGN, -(-rows // ROW_ALIGN) * ROW_ALIGN), ROW_ALIGN)


def blocks(rows: int, size: int) -> list[tuple[int, int]]:
    return [(start, min(start + size, rows)) for start in range(0, rows, size)]


def run_blocks(spans: list[tuple[int, int]], work: Callable[[int, int], None]) -> None:
    """``work(start, stop)`` for every span, outside autograd, shared between the workers.

    Each span runs exactly as it would alone, so the results do not depend on how many workers there are or
    which of them takes a span. Workers take the next span when they are free, so one that the machine's
    other work holds back takes fewer.
    """
    with engine_threads(), torch.no_grad():
        count = min(workers(), len(spans), _CPUS)
        if count <= 1:
            for start, stop in spans:
                work(start, stop)
            return
        queue = _SpanQueue(spans)
        inference = torch.is_inference_mode_enabled()
        futures = [_executor().submit(_drain, queue, work, inference) for _ in range(count - 1)]
        try:
            _drain(queue, work, inference)
        finally:
            for future in futures:
                future.result()


class _SpanQueue:
    def __init__(self, spans: list[tuple[int, int]]):
        self._spans = iter(spans)
        self._lock = threading.Lock()

    def next(self) -> tuple[int, int] | None:
        with self._lock:
            return next(self._spans, None)


def _drain(queue: _SpanQueue, work: Callable[[int, int], None], inference: bool) -> None:
    _local.in_task = True
    try:
        with engine_threads(), torch.inference_mode(inference), torch.no_grad():  # modes are per thread
            while (span := queue.next()) is not None:
                work(*span)
    finally:
        _local.in_task = False


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=max(_CPUS - 1, 1), thread_name_prefix="sparse")
        return _pool
