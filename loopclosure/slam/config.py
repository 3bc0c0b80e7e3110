"""The SLAM pipeline's configuration: front end, loop closer and outputs (``loopclosure dump-config``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from loopclosure.closer import LoopCloserConfig
from odometry.base.config import YamlConfig
from odometry.base.loop_truth import TRUE_LOOP_ROTATION_DEG, TRUE_LOOP_TRANSLATION_M
from odometry.frontend import FrontendConfig


class OutputConfig(YamlConfig):
    """What the outputs folder holds."""

    kind = "output config"

    map_voxel_size: float = Field(0.5, gt=0, description="voxel (m) of the downsampled map.ply")
    plot: bool = Field(True, description="write trajectory.png")
    save_map: bool = Field(True, description="write map.lcmap (keyframes, descriptors, clouds) for localize/merge")
    false_loop_m: float = Field(
        TRUE_LOOP_TRANSLATION_M,
        gt=0,
        description="with ground truth: an accepted loop whose relative pose is off by more (m) is false",
    )
    false_loop_deg: float = Field(
        TRUE_LOOP_ROTATION_DEG,
        gt=0,
        description="with ground truth: ... or whose relative pose is turned by more (deg) (odometry.base.loop_truth)",
    )
    # A flush rewrites the poses of every frame so far: on 4541 KITTI frames that is a few 100 ms.
    flush_every_s: float | None = Field(
        30.0,
        gt=0,
        description="during a run, write the poses, loops, pose graph and summary of the frames finished so far "
        "at most this many seconds apart, so a run killed outright (SIGKILL, power loss) loses at most that much "
        "(map files and the plot are written at the end, also after Ctrl-C / SIGTERM). None: only at the end",
    )


class SlamConfig(YamlConfig):
    """The whole pipeline: front end, loop closer, outputs (``loopclosure dump-config`` writes the defaults)."""

    kind = "SLAM config"

    frontend: FrontendConfig = Field(default_factory=FrontendConfig, description="KISS-ICP odometry, keyframes")
    loop_closer: LoopCloserConfig = Field(default_factory=LoopCloserConfig, description="loop detection and PGO")
    output: OutputConfig = Field(default_factory=OutputConfig, description="outputs folder")
    # A read-ahead process pays off only where producing a frame costs more than copying it: on 400
    # KITTI-layout HDL-64E scans it ran at 8.6 frames/s against 10.4 reading inline.
    read_workers: int | None = Field(
        None,
        ge=0,
        description="processes reading frames ahead of the odometry; 0 reads inline. None: 1 for sequences that are "
        "slow to produce (the simulator renders), else 0",
    )
    odometry_process: bool = Field(
        True,
        description="run KISS-ICP in its own process beside the loop closer (same results, both cores busy); "
        "false runs it in this process",
    )
    frame_errors: Literal["skip", "stop"] = Field(
        "skip",
        description="a frame the reader cannot produce (any reader error): skip it with a counted warning (its pose "
        "is the constant-velocity prediction), or stop the run there with the outputs of the frames before it",
    )
    odometry_backlog: int = Field(16, ge=1, description="frames the odometry process may run ahead of the loop closer")
    final_iterations: int = Field(10, ge=1, description="iSAM2 iterations of the final optimisation")
    # On 2 cores, with the odometry process keeping one busy, MinkUNeXt-SI took 105 ms per scan with 2 torch
    # threads and 67 ms with 1.
    descriptor_threads: int | None = Field(
        1,
        ge=1,
        description="torch threads of a descriptor network in this process during a run (the odometry process "
        "keeps a core busy). None: leave torch's setting",
    )
