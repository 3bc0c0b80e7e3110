"""What every benchmark shares: the machine description, timing, the printed table and the JSON file.

The JSON has the form ``{"machine": {"cpu", "threads", "gpu"}, "figures": {name: number}}`` (DESIGN.md).
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.table import Table

from odometry.base.files import write_json


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(threads: int | None = None) -> dict:
    """``{"cpu", "threads", "gpu"}``; ``threads`` defaults to torch's intra-op thread count."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"cpu": cpu_name(), "threads": threads if threads is not None else torch.get_num_threads(), "gpu": gpu}


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


@dataclass(frozen=True)
class Timing:
    """Median wall time and median CPU time of this process per call, in seconds.

    On a machine shared with other work the CPU time of a single-threaded call is the steadier measure.
    """

    wall_s: float
    cpu_s: float


def interleaved_times(
    fns: dict[str, Callable[[], object]],
    repeats: int,
    warmup: int = 1,
    statistic: Callable[[list[float]], float] = statistics.median,
) -> dict[str, Timing]:
    """Time several functions in turns (a, b, a, b, ...) so that changes of the machine's load hit them alike;
    ``statistic`` of each one's times (the median; ``min`` for a peak rate)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            fn()
            cpu[name].append(time.process_time() - start_cpu)
            wall[name].append(time.perf_counter() - start_wall)
    return {name: Timing(statistic(wall[name]), statistic(cpu[name])) for name in fns}


@dataclass(frozen=True)
class GemmRate:
    """GFLOP per wall second and per CPU second (of this process, all threads)."""

    wall_gflops: float
    cpu_gflops: float


def dense_gemm_rate(threads: int, size: int = 2048, repeats: int = 7) -> GemmRate:
    """The rate of a large square float32 ``torch.mm`` at ``threads`` threads: the machine's real GEMM rate, for
    efficiency figures that cannot exceed 1 by a badly shaped reference. The fastest of ``repeats`` runs (after a
    warm-up), not their median: a median taken in the first second of a process once came out at 45 GFLOP/s on a
    machine whose products ran at 64 a minute later, and put an efficiency at 1.02."""
    return timed_beside_dense_gemm({}, threads, size, repeats)[1]


def timed_beside_dense_gemm(
    fns: dict[str, Callable[[], object]], threads: int, size: int = 2048, repeats: int = 7
) -> tuple[dict[str, float], GemmRate]:
    """The fastest of ``repeats`` wall times of each of ``fns`` and the dense GEMM rate (`dense_gemm_rate`), all
    timed in turns at ``threads`` threads: on a machine whose speed changes from second to second (two runs a
    minute apart here gave the dense rate 95 and 134 GFLOP/s), a ratio of the two is taken at the same moments."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(0)
        a, b = torch.randn(size, size, generator=g), torch.randn(size, size, generator=g)
        best = interleaved_times({"mm": lambda: a @ b, **fns}, repeats, statistic=min)
    finally:
        torch.set_num_threads(previous)
    flops = 2.0 * size**3 / 1e9
    dense = best.pop("mm")
    return {name: timing.wall_s for name, timing in best.items()}, GemmRate(flops / dense.wall_s, flops / dense.cpu_s)


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[object]], compact: bool = False) -> None:
    """A rich table, floats to 4 significant digits; ``compact`` draws no column rules, so that a wide table
    still reads at 80 columns."""
    from rich import box

    if compact:
        table = Table(title=title, box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, collapse_padding=True)
    else:
        table = Table(title=title)
    for header in headers:
        table.add_column(header, justify="left" if header == headers[0] else "right", no_wrap=compact)
    for row in rows:
        table.add_row(*(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row))
    Console(width=max(Console().width, 80 if compact else 120)).print(table)  # no wrapped rows when piped


def save_benchmark(path: str | Path | None, figures: dict, machine: dict, **extra) -> None:
    """Write the benchmark JSON, ``{"machine", "figures"}`` and any ``extra`` keys (nothing when ``path`` is
    None): atomically, keys sorted, a figure that could not be measured (NaN) as null."""
    if path is None:
        return
    write_json(path, {"machine": machine, "figures": figures, **extra}, sort_keys=True)
