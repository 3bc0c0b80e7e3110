"""Held-out place recognition of the shipped MinkUNeXt-SI weights next to Scan Context, per LiDAR.

``python -m eval.bench.recall [--quick] [--json PATH] [--weights PATH]``

World: the simulated campus ``sim:campus?seed=201`` (training used seeds 101-103, so every place here is
unseen), sessions 0 and 2 (different routes over the same streets, another season, other parked cars and
traffic), 400 m each, one scan every 10 m (every 2nd of the scans spaced 5 m apart). For each sensor
(VLP-16, HDL-32E, HDL-64E, OS1-128) both sessions are rendered with that sensor and evaluated with the
PointNetVLAD cross-session protocol (`eval.protocols.pnv.evaluate_runs`: each session is in turn the
database and the other the queries, true neighbours within 10 m of ground truth, mean over the ordered
pairs). MinkUNeXt-SI ranks by Euclidean distance; Scan Context by its ring key (10 candidates) re-ranked with
its column-shift distance, both on the same query/database sets. Scans are cached in
``~/.cache/loopclosure/eval`` (rendered once).

``--quick`` keeps the first 12 of those scans per session (the figures then rest on few queries).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from eval.bench.common import machine_info, print_table, save_benchmark
from eval.protocols.describe import descriptor_ranker
from eval.protocols.pnv import PAPER_RADII, Run, evaluate_runs
from loopclosure.descriptor import load_descriptor
from loopclosure.training.data import ScanSet, scan_set
from odometry.base.progress import progress_bar
from odometry.datasets import open_sequence

SENSORS = ("vlp16", "hdl32", "hdl64", "os1_128")
WORLD = "sim:campus?seed=201&sessions=4&session={session}&sensor={sensor}&length_m=400"
SESSIONS = (0, 2)
SPACING_M = 5.0
EVERY = 2  # of the 5 m scans: one every 10 m, about 40 per session
QUICK_SCANS = 12
BATCH = 1  # on CPU, batching scans did not pay with the sparse engine (measured 0.75 vs 0.36 CPU s per scan)
CACHE = "~/.cache/loopclosure/eval"


def session_scans(sensor: str, quick: bool) -> list[tuple[str, ScanSet, np.ndarray]]:
    """(name, scans, ground-truth xy) of each evaluated session rendered with ``sensor``."""
    out = []
    for session in SESSIONS:
        sequence = open_sequence(WORLD.format(session=session, sensor=sensor))
        scans = scan_set([sequence], SPACING_M, CACHE)
        scans = scans.subset(np.arange(0, len(scans), EVERY))
        if quick:
            scans = scans.subset(np.arange(min(QUICK_SCANS, len(scans))))
        truth_xy = sequence.gt_poses[scans.frame, :2, 3]
        out.append((f"s{session}-{sensor}", scans, truth_xy))
    return out


def describe(descriptor, scans: ScanSet, sensor: str, label: str) -> tuple[np.ndarray, float]:
    """Descriptors of every scan (``describe_many`` on groups of BATCH scans) and the mean wall seconds per scan."""
    rows, elapsed = [], 0.0
    with progress_bar(transient=True) as bar:
        task = bar.add_task(label, total=len(scans), unit="scans")
        for first in range(0, len(scans), BATCH):
            group = [scans.scan(i) for i in range(first, min(first + BATCH, len(scans)))]
            start = time.perf_counter()
            rows.append(descriptor.describe_many(group, sensor))
            elapsed += time.perf_counter() - start
            bar.advance(task, len(group))
    return np.concatenate(rows), elapsed / max(len(scans), 1)


def evaluate_sensor(sensor: str, descriptors: dict, quick: bool) -> dict[str, float]:
    sessions = session_scans(sensor, quick)
    figures = {}
    for name, descriptor in descriptors.items():
        runs, per_scan = [], []
        for run_name, scans, truth_xy in sessions:
            desc, seconds = describe(descriptor, scans, sensor, f"{name} {run_name}")
            runs.append(Run(run_name, desc, truth_xy))
            per_scan.append(seconds)
        result = evaluate_runs(runs, radius=PAPER_RADII["sim"], ranker=descriptor_ranker(descriptor))
        figures[f"recall1_{name}_{sensor}"] = result.recall_at_1
        figures[f"recall1pct_{name}_{sensor}"] = result.one_percent
        figures[f"ms_per_scan_{name}_{sensor}"] = 1000.0 * float(np.mean(per_scan))
        figures[f"queries_evaluated_{sensor}"] = int(sum(p.result.evaluated for p in result.pairs))
    return figures


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"first {QUICK_SCANS} scans of each session")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--weights", default="minkunext-si", help="MinkUNeXt-SI checkpoint (default: shipped)")
    parser.add_argument("--sensors", default=",".join(SENSORS), help="comma-separated subset of the sensors")
    args = parser.parse_args(argv)

    descriptors = {
        "minkunext": load_descriptor(args.weights),
        "scancontext": load_descriptor("scancontext"),
    }
    figures: dict[str, float] = {}
    sensors = [s.strip() for s in args.sensors.split(",") if s.strip()]
    with torch.inference_mode():
        for sensor in sensors:
            figures.update(evaluate_sensor(sensor, descriptors, args.quick))
    rows = [
        [
            sensor,
            figures[f"recall1_minkunext_{sensor}"],
            figures[f"recall1pct_minkunext_{sensor}"],
            figures[f"recall1_scancontext_{sensor}"],
            figures[f"recall1pct_scancontext_{sensor}"],
            figures[f"queries_evaluated_{sensor}"],
        ]
        for sensor in sensors
    ]
    title = "Recall (%) on the held-out campus (seed 201), PNV cross-session, 10 m" + (" [quick]" if args.quick else "")
    print_table(title, ["sensor", "MinkUNeXt R@1", "MinkUNeXt R@1%", "SC R@1", "SC R@1%", "queries"], rows)
    save_benchmark(args.json, figures, machine_info())


if __name__ == "__main__":
    main()
