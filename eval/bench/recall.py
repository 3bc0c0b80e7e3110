"""Held-out place recognition: MinkUNeXt-SI next to Scan Context per LiDAR and per revisit condition.

``python -m eval.bench.recall [--quick] [--json PATH] [--weights PATH] [--worlds SEED,... | --split val]``

The benchmark (`loopclosure.training.revisit_bench`): on each simulated campus a summer database drive of
about 260 scans (one every 3 m, so Recall@1% looks at the first 3 answers) and query drives over the same
route revisiting it in the same direction, in the opposite direction, one lane (3.5 m) to the side and in
three other seasons, each with other traffic and sensor noise; the same-direction queries also search the
databases of the other LiDARs (cross_sensor). Per world, LiDAR and condition 30 queries, chosen from the poses
so that every true neighbour (within 10 m) agrees on the condition. Default worlds: the held-out seeds
201-203, which only report; ``--split val`` takes the validation seeds 301-303, the ones for choosing between
training runs. Training uses seeds 101-112 (the shipped config 101-106).

MinkUNeXt-SI ranks by Euclidean distance; Scan Context by its ring key (10 candidates) re-ranked with its
column-shift distance. Recall is pooled over queries; the bracketed ranges are 95 % Wilson score intervals
over those queries (``..._ci95`` in the JSON). Scans are rendered once into ``~/.cache/loopclosure/eval``.

``--quick``: the first world only, with 12 queries per condition and LiDAR (the same database).
``--render-jobs``: background processes rendering the next world and LiDAR while this one is described.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from eval.bench.common import machine_info, print_table, save_benchmark
from eval.protocols.describe import descriptor_ranker
from loopclosure.descriptor import load_descriptor
from loopclosure.training.revisit_bench import (
    BENCHMARK,
    CACHE_DIR,
    QUICK,
    SENSORS,
    SPLITS,
    Method,
    RevisitResult,
    evaluate,
)
from loopclosure.training.revisits import CONDITIONS
from odometry.base.errors import ConfigError

METHODS = ("minkunext", "scancontext")
LABELS = {"minkunext": "MinkUNeXt-SI", "scancontext": "Scan Context"}


def _int_list(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--worlds takes comma-separated integer seeds, got {text!r}") from None


def _names(text: str, known: tuple[str, ...], option: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = sorted(set(names) - set(known))
    if unknown or not names:
        raise ConfigError(f"{option} takes a comma-separated subset of {', '.join(known)}, got {text!r}")
    return names


def _with_ci(figures: dict, key: str) -> str:
    low, high = figures[f"{key}_ci95"]
    return f"{figures[key]:.1f} [{low:.1f}, {high:.1f}]"


def _print_tables(result: RevisitResult, methods: list[str], sensors: list[str], title: str) -> dict:
    figures = {}
    for method in methods:
        figures.update(result.figures(method, sensors))
    headers = ["", "queries"] + [f"{LABELS[m]} {what}" for m in methods for what in ("R@1", "R@1%")]
    for names, heading in ((sensors, "LiDAR"), (CONDITIONS, "condition")):
        rows = [
            [name, figures[f"queries_{name}"]]
            + [_with_ci(figures, f"{key}_{m}_{name}") for m in methods for key in ("recall1", "recall1pct")]
            for name in names
        ]
        print_table(f"{title}: Recall (%) per {heading}, [95 % Wilson interval]", [heading, *headers[1:]], rows)
    for m in methods:
        rows = [
            [q] + ["" if q == db else f"{figures[f'recall1_{m}_cross_{q}_in_{db}']:.1f}" for db in sensors]
            for q in sensors
        ]
        print_table(
            f"{title}: {LABELS[m]} cross_sensor Recall@1 (%), query LiDAR x database LiDAR", ["", *sensors], rows
        )
    return figures


def _timing(result: RevisitResult, methods: list[str], total: float) -> tuple[dict, list[list[str]]]:
    """The timing figures and the rows of the timing table."""
    seconds, rendered = result.seconds, result.scans["rendered"]
    described = max(result.scans["described"], 1)  # by each method
    figures = {
        "seconds_total": total,
        "seconds_render": seconds["render"],
        "seconds_render_cpu": seconds["render_cpu"],
        "seconds_render_wait": seconds["wait"],
        "scans_rendered": rendered,
        "scans_per_method": described,
    }
    rows = [
        ["total", f"{total:.0f}", ""],
        ["rendering (background)", f"{seconds['render']:.0f}", f"{seconds['render_cpu']:.0f} ({rendered} scans)"],
        ["waiting for the renders", f"{seconds['wait']:.0f}", ""],
    ]
    for name in methods:
        figures[f"ms_per_scan_{name}"] = 1000.0 * seconds[f"describe_{name}"] / described
        figures[f"cpu_ms_per_scan_{name}"] = 1000.0 * seconds[f"describe_{name}_cpu"] / described
        wall, cpu = seconds[f"describe_{name}"], seconds[f"describe_{name}_cpu"]
        rows.append([f"describing, {LABELS[name]}", f"{wall:.0f}", f"{cpu:.0f} ({described} scans)"])
    return figures, rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="first world only, 12 queries per condition")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--weights", default="minkunext-si", help="MinkUNeXt-SI checkpoint (default: shipped)")
    parser.add_argument("--split", choices=sorted(SPLITS), default="test", help="held-out (test) or validation worlds")
    parser.add_argument("--worlds", default=None, help="comma-separated campus seeds (overrides --split)")
    parser.add_argument("--sensors", default=",".join(SENSORS), help="comma-separated subset of the LiDARs")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of the methods")
    parser.add_argument("--render-jobs", type=int, default=1, help="background rendering processes (0: none)")
    parser.add_argument("--cache", default=CACHE_DIR, help=f"rendered scans (default {CACHE_DIR})")
    args = parser.parse_args(argv)

    worlds = list(SPLITS[args.split] if args.worlds is None else _int_list(args.worlds))
    worlds = worlds[:1] if args.quick else worlds
    sensors = _names(args.sensors, SENSORS, "--sensors")
    methods = _names(args.methods, METHODS, "--methods")
    descriptors = {name: load_descriptor(args.weights if name == "minkunext" else "scancontext") for name in methods}
    start = time.perf_counter()
    with torch.inference_mode():
        result = evaluate(
            {name: Method(d.describe_many, descriptor_ranker(d)) for name, d in descriptors.items()},
            worlds,
            sensors,
            QUICK if args.quick else BENCHMARK,
            cache_dir=args.cache,
            render_workers=args.render_jobs,
        )
    total = time.perf_counter() - start
    title = f"worlds {','.join(map(str, worlds))}" + (" [quick]" if args.quick else "")
    figures = _print_tables(result, methods, sensors, title)
    timing, rows = _timing(result, methods, total)
    figures.update(timing, worlds=worlds)
    print_table(f"{title}: time", ["step", "wall s", "CPU s"], rows)
    save_benchmark(args.json, figures, machine_info())


if __name__ == "__main__":
    main()
