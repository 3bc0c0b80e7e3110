"""How the engine uses threads: every BLAS call single-threaded, parallel work in fixed blocks on its own pool.

A multi-threaded BLAS chooses how to split a product by the thread count and the CPU: MKL split long
reductions between threads on an Intel Xeon and small 5-7 row products on an AMD EPYC, so the same network gave
other bits with 2 threads than with 1. Here the split never depends on threads: a product is cut into row blocks
whose sizes depend only on its shape, each block is one single-threaded BLAS call, and the blocks are shared
out between worker threads. The bits are those of the blocks, whatever the number of workers.

Inside ``engine_threads()`` torch runs with one intra-op thread and the engine's workers are as many as the
caller's ``torch.get_num_threads()`` was on entry, but never more than the CPUs that other processes leave
free (``free_cpus``: on Linux, the busy time of this process's CPUs in ``/proc/stat`` over the last quarter
second, less this process's own): a worker sharing its core with a busy process holds every other worker up
at the end of each layer, so beside one busy process on two cores the full network took 1.08-1.12x its
single-threaded time with two workers. Workers wait on a lock, not in OpenMP's spin loop.
"""

from __future__ import annotations

import os
import threading
import time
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
_torch_threads = 1  # torch's intra-op threads when the outermost scope opened, given back when it closes
_scope_workers = 1  # the engine's workers in the open scopes
_pool: ThreadPoolExecutor | None = None
_SHARE_INTERVAL_S = 0.25  # a measurement of the other processes' CPU use stands this long


class _CpuShare:
    """How many of this process's CPUs the other processes leave free, from the busy time ``/proc/stat`` counts
    on them less this process's own CPU time, over the interval since the last measurement."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, own_time: Callable[[], float] = time.process_time):
        self._clock, self._own_time = clock, own_time
        self._cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        self._tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01
        self._last: tuple[float, float, float] | None = None  # (wall, own CPU, busy CPU seconds)
        self._free = len(self._cpus) or _CPUS

    def _busy_seconds(self) -> float | None:
        try:
            with open("/proc/stat") as stat:
                lines = stat.read().splitlines()
        except OSError:
            return None
        wanted = {f"cpu{k}" for k in self._cpus}
        ticks = 0
        for line in lines:
            fields = line.split()
            if fields and fields[0] in wanted:  # user nice system idle iowait irq softirq steal ...
                values = [int(v) for v in fields[1:9]]
                ticks += sum(values) - values[3] - values[4]
        return ticks * self._tick_s

    def free_cpus(self) -> int:
        now = self._clock()
        if self._last is not None and now - self._last[0] < _SHARE_INTERVAL_S:
            return self._free
        busy = self._busy_seconds()
        if busy is None:
            return self._free
        own = self._own_time()
        if self._last is not None:
            wall, own_before, busy_before = self._last
            others = max(0.0, (busy - busy_before) - (own - own_before)) / (now - wall)
            self._free = max(1, round(len(self._cpus) - others))
        self._last = (now, own, busy)
        return self._free


_cpu_share = _CpuShare()


@contextmanager
def engine_threads() -> Iterator[None]:
    """Run torch with one intra-op thread; the engine's workers take the caller's thread count, capped at the
    CPUs the other processes leave free (``_CpuShare``). Re-entrant."""
    global _open_scopes, _torch_threads, _scope_workers
    if getattr(_local, "depth", 0):
        _local.depth += 1
        try:
            yield
        finally:
            _local.depth -= 1
        return
    with _lock:
        if _open_scopes == 0:
            _torch_threads = torch.get_num_threads()
            _scope_workers = min(_torch_threads, _cpu_share.free_cpus()) if _torch_threads > 1 else 1
            if _torch_threads != 1:
                torch.set_num_threads(1)
        _open_scopes += 1
    _local.depth = 1
    try:
        yield
    finally:
        _local.depth = 0
        with _lock:
            _open_scopes -= 1
            if _open_scopes == 0 and _torch_threads != 1:
                torch.set_num_threads(_torch_threads)


def workers() -> int:
    """Threads the engine may use now: the scope's workers inside a scope, else torch's thread count; 1 inside
    a task (tasks do not fan out again: a worker waiting on the pool it belongs to would wait forever)."""
    if getattr(_local, "in_task", False):
        return 1
    return _scope_workers if getattr(_local, "depth", 0) else torch.get_num_threads()


def block_rows(rows: int, macs_per_row: int) -> int:
    """Rows per block of a product with ``macs_per_row`` multiply-adds per row, about `BLOCK_MACS` each; a
    function of the shape only."""
    return _even_split(rows, max(MIN_BLOCK_ROWS, BLOCK_MACS // max(macs_per_row, 1)))


def _even_split(rows: int, wanted: int) -> int:
    """Rows per block for blocks of about ``wanted`` rows, an even number of them of about equal size (nine
    blocks of which the last was small left one of two workers idle for a tenth of the 1x1 products' time),
    each a multiple of `ROW_ALIGN` rows but the last."""
    count = -(-rows // wanted)
    count += count % 2 if count > 1 else 0
    size = -(-rows // max(count, 1))
    return max(-(-size // ROW_ALIGN) * ROW_ALIGN, ROW_ALIGN)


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


#: Elements of a block of a row-wise map (``map_rows``): ~1 MB of float32, a tenth of a millisecond of work.
MAP_BLOCK_ELEMENTS = 1 << 18


def map_rows(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` for a ``fn`` that works on each row of ``x`` on its own (elementwise, layer norm), with the rows
    shared out between the engine's workers; ``fn`` must keep the row count. The bits are those of one call,
    since no row's result depends on the others. Under autograd (a ``x`` that needs a gradient) it is one call.
    """
    rows = x.shape[0]
    width = x[0].numel() if rows else 1
    size = _even_split(rows, max(ROW_ALIGN, MAP_BLOCK_ELEMENTS // max(width, 1)))
    if rows <= size or workers() <= 1 or (x.requires_grad and torch.is_grad_enabled()) or x.device.type != "cpu":
        return fn(x)
    probe = fn(x[:1])  # one row, for the result's width and dtype
    out = probe.new_empty((rows, *probe.shape[1:]))
    run_blocks(blocks(rows, size), lambda start, stop: out[start:stop].copy_(fn(x[start:stop])))
    return out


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
