"""`SlamResult`: what a SLAM run produced, the record its outputs folder is written from."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from loopclosure.closer import LoopCloser
from loopclosure.slam.config import SlamConfig
from loopclosure.types import LoopConstraint


@dataclass
class SlamResult:
    """What a run produced (the same content as its outputs folder).

    Attributes:
        out_dir: the outputs folder.
        config: the run's configuration.
        sequence: the sequence's URI (or name); sensor / descriptor: their names.
        poses: (M, 4, 4) optimised ``T_world_sensor`` of every frame processed.
        odometry_poses: (M, 4, 4) front-end poses of the same frames.
        stamps: (M,) seconds.
        gt_poses: (M, 4, 4) ground truth of the same frames re-expressed in the first frame (like the
            estimates), or None when the sequence has none.
        keyframe_frames: frame index of each keyframe id.
        constraints: every loop candidate verified (accepted and rejected).
        closer: the loop closer, holding the map (keyframes, their clouds, the pose graph).
        summary: the content of summary.json.
    """

    out_dir: Path
    config: SlamConfig
    sequence: str
    sensor: str
    descriptor: str
    poses: np.ndarray
    odometry_poses: np.ndarray
    stamps: np.ndarray
    gt_poses: np.ndarray | None
    keyframe_frames: list[int]
    constraints: list[LoopConstraint]
    closer: LoopCloser
    summary: dict = field(default_factory=dict)

    @property
    def accepted_loops(self) -> list[LoopConstraint]:
        return [c for c in self.constraints if c.accepted]
