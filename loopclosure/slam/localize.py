"""Relocalising a new sequence against a saved map: odometry per frame, a localisation attempt per keyframe,
and per-frame map poses from the latest successful one. Writes ``poses_tum.txt`` (map frame),
``localize.csv`` (one row per keyframe attempt) and ``summary.json``; a stopped run keeps what it finished."""

from __future__ import annotations

import csv
import math
import os
import time
import warnings
from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from loopclosure.closer import LocalizationResult, LoopCloser
from loopclosure.slam.config import SlamConfig
from loopclosure.slam.descriptors import torch_threads
from loopclosure.slam.frames import check_registered, check_stamps, fill_unknown_stamps
from loopclosure.slam.odometry_process import odometry_stream
from loopclosure.slam.run_folder import outputs_folder
from loopclosure.slam.timing import StageTimer
from odometry.base.files import atomic_write, write_json
from odometry.base.geometry import invert
from odometry.base.pose_files import write_tum_poses
from odometry.base.processes import deferring_stops, stop_on_signals, stopped_by
from odometry.base.progress import progress_bar
from odometry.frame import Sequence, frames_to_read


@dataclass
class LocalizeResult:
    """Relocalisation of a sequence against a map.

    Attributes:
        attempts: per keyframe of the new sequence: (frame index, LocalizationResult or None).
        poses: (M, 4, 4) ``T_map_sensor`` per frame (NaN until the first success), from the latest successful
            localisation composed with the odometry since.
        stamps: (M,) seconds.
        out_dir: the outputs folder.
        summary: the content of summary.json (counts, ``finished``, ``stopped_by`` as for a SLAM run).
    """

    attempts: list[tuple[int, LocalizationResult | None]]
    poses: np.ndarray
    stamps: np.ndarray
    out_dir: Path | None = None
    summary: dict = field(default_factory=dict)

    @property
    def successes(self) -> int:
        return sum(r is not None for _, r in self.attempts)


#: The files of a localize run's outputs folder.
LOCALIZE_FILES = ("poses_tum.txt", "localize.csv", "summary.json")
#: Bytes per frame of those files (a TUM pose line and a csv row), with margin; and the summary.
BYTES_PER_FRAME, FIXED_BYTES = 400, 100_000


def run_localize(
    map_path: str | os.PathLike[str],
    sequence: Sequence | str,
    config: SlamConfig | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    max_frames: int | None = None,
    overwrite: bool = False,
    started: Callable[[Path], None] | None = None,
) -> LocalizeResult:
    """Relocalise every keyframe of ``sequence`` in the saved map; write poses and localize.csv to ``out_dir``
    (None: a new ``results/localize/<date>_<time>``).

    Checked before the first frame, as for `run_slam`: ``max_frames``, the stamps, the map file and the outputs
    folder (``overwrite`` replaces an earlier run's outputs); then ``started`` is called with the folder. A
    stopped run (Ctrl-C, SIGTERM, an error) writes
    what it finished; during the run the outputs are flushed every ``config.output.flush_every_s`` seconds.
    """
    from odometry.datasets import open_sequence

    config = config or SlamConfig()
    if isinstance(sequence, str):
        sequence = open_sequence(sequence)
    count = frames_to_read(sequence, max_frames)
    check_stamps(sequence, count)
    closer = LoopCloser.load(map_path, sensor=sequence.sensor)
    needed = FIXED_BYTES + BYTES_PER_FRAME * count
    out = outputs_folder(out_dir, LOCALIZE_FILES, needed, overwrite, root=Path("results") / "localize")
    if started is not None:
        started(out)
    return Relocalisation(closer, sequence, config, count, out, str(map_path)).run(progress)


class Relocalisation:
    """One localize run; `run` performs it (see `run_localize`)."""

    def __init__(self, closer: LoopCloser, sequence: Sequence, config: SlamConfig, count: int, out: Path, map_name):
        self.closer, self.sequence, self.config, self.count, self.out = closer, sequence, config, count, out
        self.map_name = map_name
        self.attempts: list[tuple[int, LocalizationResult | None]] = []
        self.stamps: list[float] = []
        self.odometry: list[np.ndarray] = []
        self.map_from_odom: list[np.ndarray | None] = []
        self.skipped: list[tuple[int, str]] = []
        self.T_map_odom: np.ndarray | None = None
        self.started = self.flushed = time.perf_counter()

    def run(self, progress: bool = True) -> LocalizeResult:
        with stop_on_signals():
            try:
                self._steps(progress)
            except BaseException as err:
                try:
                    self._write(stopped=err)
                except Exception as write_err:
                    warnings.warn(f"writing the partial outputs failed: {write_err}", stacklevel=2)
                raise
            with deferring_stops():
                result = self._write()
        check_registered(self.skipped, len(result.stamps), result.summary["sequence"])
        return result

    def _steps(self, progress: bool) -> None:
        with (
            progress_bar(transient=not progress) as bar,
            closing(odometry_stream(self.sequence, self.count, self.config, StageTimer())) as steps,
            torch_threads(self.config.descriptor_threads),
        ):
            task = bar.add_task("localize", total=self.count, unit="frames", visible=progress)
            for step in steps:
                if step.skipped:
                    self.skipped.append((step.frame_index, step.reason))
                if step.keyframe is not None:
                    found = self.closer.localize(step.keyframe.points, step.keyframe.intensity)
                    self.attempts.append((step.frame_index, found))
                    if found is not None:
                        self.T_map_odom = found.pose @ invert(step.pose)
                self.stamps.append(step.stamp)
                self.odometry.append(step.pose)
                self.map_from_odom.append(self.T_map_odom)
                bar.advance(task)
                every = self.config.output.flush_every_s
                if every is not None and time.perf_counter() - self.flushed >= every:
                    self._write(finished=False)
                    self.flushed = time.perf_counter()

    def _write(self, finished: bool = True, stopped: BaseException | None = None) -> LocalizeResult:
        odometry = np.stack(self.odometry) if self.odometry else np.zeros((0, 4, 4))
        stamps = fill_unknown_stamps(self.stamps, self.sequence.sensor.rate_hz)
        result = LocalizeResult(list(self.attempts), _map_poses(odometry, self.map_from_odom), stamps, self.out)
        result.summary = {
            "map": self.map_name,
            "sequence": getattr(self.sequence, "uri", "") or self.sequence.name,
            "frames": len(stamps),
            "frames_in_sequence": len(self.sequence),
            "frames_skipped": len(self.skipped),
            "keyframes_tried": len(result.attempts),
            "keyframes_localised": result.successes,
            "finished": finished and stopped is None,
            "stopped_by": None if stopped is None else stopped_by(stopped),
            "interrupted": None if stopped is None else f"{type(stopped).__name__}: {stopped}",
            "wall_s": time.perf_counter() - self.started,
        }
        write_localization(self.out, result)
        return result


def _map_poses(odometry: np.ndarray, map_from_odom: list[np.ndarray | None]) -> np.ndarray:
    """Frames before the first success take the first map<-odometry transform; NaN when none was found."""
    first = next((T for T in map_from_odom if T is not None), None)
    if first is None:
        return np.full_like(odometry, math.nan)
    out = np.empty_like(odometry)
    current = first
    for k, (pose, T) in enumerate(zip(odometry, map_from_odom, strict=True)):
        current = current if T is None else T
        out[k] = current @ pose
    return out


def write_localization(out: Path, result: LocalizeResult) -> None:
    """poses_tum.txt (map frame, the frames from the first successful localisation on), localize.csv and,
    last, summary.json."""
    known = np.isfinite(result.poses).all(axis=(1, 2))
    write_tum_poses(out / "poses_tum.txt", result.stamps[known], result.poses[known])
    with atomic_write(out / "localize.csv") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", "success", "match_keyframe", "rmse", "inlier_ratio", "descriptor_distance"])
        for frame, found in result.attempts:
            if found is None:
                writer.writerow([frame, 0, -1, "nan", "nan", "nan"])
            else:
                writer.writerow(
                    [
                        frame,
                        1,
                        found.match_id,
                        repr(found.rmse),
                        repr(found.inlier_ratio),
                        repr(found.descriptor_distance),
                    ]
                )
    write_json(out / "summary.json", result.summary)
