"""Relocalising a new sequence against a saved map: odometry per frame, a localisation attempt per keyframe,
and per-frame map poses from the latest successful one. Writes ``poses_tum.txt`` (map frame) and
``localize.csv`` (one row per keyframe attempt)."""

from __future__ import annotations

import csv
import math
import os
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from loopclosure.closer import LocalizationResult, LoopCloser
from loopclosure.slam.config import SlamConfig
from loopclosure.slam.descriptors import torch_threads
from loopclosure.slam.odometry_process import odometry_stream
from loopclosure.slam.timing import StageTimer
from odometry.base.files import atomic_write
from odometry.base.geometry import invert
from odometry.base.pose_files import write_tum_poses
from odometry.base.progress import progress_bar
from odometry.frame import Sequence


@dataclass
class LocalizeResult:
    """Relocalisation of a sequence against a map.

    Attributes:
        attempts: per keyframe of the new sequence: (frame index, LocalizationResult or None).
        poses: (M, 4, 4) ``T_map_sensor`` per frame (NaN until the first success), from the latest successful
            localisation composed with the odometry since.
        stamps: (M,) seconds.
    """

    attempts: list[tuple[int, LocalizationResult | None]]
    poses: np.ndarray
    stamps: np.ndarray

    @property
    def successes(self) -> int:
        return sum(r is not None for _, r in self.attempts)


def run_localize(
    map_path: str | os.PathLike[str],
    sequence: Sequence | str,
    config: SlamConfig | None = None,
    out_dir: str | os.PathLike[str] = "localize",
    progress: bool = True,
    max_frames: int | None = None,
) -> LocalizeResult:
    """Relocalise every keyframe of ``sequence`` in the saved map; write poses and localize.csv to ``out_dir``."""
    from odometry.datasets import open_sequence

    config = config or SlamConfig()
    if isinstance(sequence, str):
        sequence = open_sequence(sequence)
    closer = LoopCloser.load(map_path, sensor=sequence.sensor)
    count = len(sequence) if max_frames is None else min(max_frames, len(sequence))
    attempts: list[tuple[int, LocalizationResult | None]] = []
    stamps, odometry, map_from_odom = [], [], []
    T_map_odom = None
    with (
        progress_bar(transient=not progress) as bar,
        closing(odometry_stream(sequence, count, config, StageTimer())) as steps,
        torch_threads(config.descriptor_threads),
    ):
        task = bar.add_task("localize", total=count, unit="frames", visible=progress)
        for step in steps:
            if step.keyframe is not None:
                found = closer.localize(step.keyframe.points, step.keyframe.intensity)
                attempts.append((step.frame_index, found))
                if found is not None:
                    T_map_odom = found.pose @ invert(step.pose)
            stamps.append(step.stamp)
            odometry.append(step.pose)
            map_from_odom.append(T_map_odom)
            bar.advance(task)
    poses = _map_poses(np.stack(odometry), map_from_odom)
    result = LocalizeResult(attempts, poses, np.asarray(stamps))
    write_localization(Path(out_dir), result)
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
    """poses_tum.txt (map frame, the frames from the first successful localisation on) and localize.csv."""
    out.mkdir(parents=True, exist_ok=True)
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
