"""A one-table summary of a sequence (``loopclosure info URI``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from odometry.frame import Sequence, frames_to_read, read_frame


@dataclass
class SequenceSummary:
    name: str
    scheme: str
    sensor: str
    frames: int
    points_min: int
    points_median: float
    points_max: int
    intensity_min: float | None
    intensity_max: float | None
    intensity_dtype: str | None
    per_point_time: bool
    ground_truth: str
    path_length_m: float | None
    duration_s: float

    def rows(self) -> list[tuple[str, str]]:
        intensity = (
            "none"
            if self.intensity_min is None
            else f"[{self.intensity_min:.4g}, {self.intensity_max:.4g}] ({self.intensity_dtype})"
        )
        length = "n/a" if self.path_length_m is None else f"{self.path_length_m:.1f} m"
        return [
            ("sequence", self.name),
            ("reader", self.scheme),
            ("sensor", self.sensor),
            ("frames", str(self.frames)),
            ("points/frame min / median / max", f"{self.points_min} / {self.points_median:.0f} / {self.points_max}"),
            ("intensity", intensity),
            ("per-point time", "yes" if self.per_point_time else "no"),
            ("ground truth", self.ground_truth),
            ("path length", length),
            ("duration", f"{self.duration_s:.1f} s"),
        ]


def summarize(sequence: Sequence, max_frames: int | None = None, progress=None) -> SequenceSummary:
    """Read the frames (all, or ``max_frames`` spread evenly) and gather the figures of the summary."""
    count = len(sequence)
    wanted = frames_to_read(sequence, max_frames)
    indices = np.unique(np.linspace(0, count - 1, wanted).round().astype(int))
    sizes, lows, highs, has_time, dtype = [], [], [], False, None
    for index in indices:
        frame = read_frame(sequence, int(index))
        sizes.append(len(frame))
        if frame.intensity is not None and len(frame.intensity):
            lows.append(float(frame.intensity.min()))
            highs.append(float(frame.intensity.max()))
            dtype = sequence.sensor.intensity_dtype
        has_time |= frame.times is not None
        if progress is not None:
            progress()
    if sequence.gt_poses is not None:
        truth = "poses"
    elif sequence.positions is not None:
        truth = "positions"
    else:
        truth = "none"
    stamps = sequence.stamps
    return SequenceSummary(
        name=sequence.name,
        scheme=sequence.scheme,
        sensor=sequence.sensor.name,
        frames=count,
        points_min=int(min(sizes)),
        points_median=float(np.median(sizes)),
        points_max=int(max(sizes)),
        intensity_min=min(lows) if lows else None,
        intensity_max=max(highs) if highs else None,
        intensity_dtype=dtype,
        per_point_time=has_time,
        ground_truth=truth,
        path_length_m=sequence.path_length(),
        duration_s=float(stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0,
    )
