"""The SLAM pipeline: sequence -> KISS-ICP front end -> LoopCloser -> optimised trajectory, loops and map.

This module is the composition root: it is the one place (with the CLI) where ``odometry`` and the loop-closure
core meet, and it may use ``eval.metrics`` for the summary figures.

``run_slam(sequence, config, out_dir)`` reads every frame (rendered or read ahead in worker processes), runs the
front end (in its own process, a few frames ahead, so that odometry and loop closure use two cores), hands each
keyframe to ``LoopCloser.add_keyframe`` (describe, retrieve, verify, pose graph), runs a final optimisation, gives
non-keyframes their poses by the pose graph's SE(3) interpolation of keyframe corrections, and writes the outputs
folder (see `loopclosure.outputs`). A run that is interrupted (Ctrl-C or an exception mid-sequence) still writes
the outputs of the frames it finished, each file atomically, and then re-raises.

``run_localize(map_path, sequence, ...)`` relocalises a new sequence against a saved map: odometry per frame, a
localisation attempt per keyframe, and per-frame map poses from the latest successful one.
"""

from __future__ import annotations

import math
import os
import pickle
import queue
import signal
import sys
import time
import warnings
from collections import defaultdict
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

from loopclosure.closer import LocalizationResult, LoopCloser, LoopCloserConfig
from loopclosure.config import YamlConfig
from loopclosure.errors import ConfigError, DataError
from loopclosure.geometry import invert
from loopclosure.types import LoopConstraint
from odometry.frame import Frame, Sequence
from odometry.frontend import Frontend, FrontendConfig, OdometryStep, SkippedFrameWarning, warn_skipped

DESCRIPTOR_NAMES = ("minkunext-si", "scancontext")


class OutputConfig(BaseModel):
    """What the outputs folder holds."""

    model_config = ConfigDict(extra="forbid")

    map_voxel_size: float = Field(0.5, gt=0, description="voxel (m) of the downsampled map.ply")
    plot: bool = Field(True, description="write trajectory.png")
    save_map: bool = Field(True, description="write map.lcmap (keyframes, descriptors, clouds) for localize/merge")
    false_loop_m: float = Field(
        2.0, gt=0, description="with ground truth: an accepted loop whose relative pose is off by more is false"
    )


class SlamConfig(YamlConfig):
    """The whole pipeline: front end, loop closer, outputs (``loopclosure dump-config`` writes the defaults)."""

    kind = "SLAM config"

    frontend: FrontendConfig = Field(default_factory=FrontendConfig, description="KISS-ICP odometry, keyframes")
    loop_closer: LoopCloserConfig = Field(default_factory=LoopCloserConfig, description="loop detection and PGO")
    output: OutputConfig = Field(default_factory=OutputConfig, description="outputs folder")
    read_workers: int | None = Field(
        None,
        ge=0,
        description="processes reading frames ahead of the odometry; 0 reads inline. None: 1 for sequences that are "
        "slow to produce (the simulator renders), else 0 (another process only adds copies: 10.4 vs 8.6 frames/s "
        "on 400 KITTI-layout HDL-64E scans)",
    )
    odometry_process: bool = Field(
        True,
        description="run KISS-ICP in its own process beside the loop closer (same results, both cores busy); "
        "false runs it in this process",
    )
    odometry_backlog: int = Field(16, ge=1, description="frames the odometry process may run ahead of the loop closer")
    final_iterations: int = Field(10, ge=1, description="iSAM2 iterations of the final optimisation")
    descriptor_threads: int | None = Field(
        1,
        ge=1,
        description="torch threads of a descriptor network in this process during a run; the odometry process "
        "keeps a core busy (on 2 cores, MinkUNeXt-SI took 105 ms per scan with 2 threads beside it, 67 with 1). "
        "None: leave torch's setting",
    )

    def to_yaml(self) -> str:
        """Every option with its value, each under a comment saying what it does."""
        return "\n".join(_commented_yaml(self)) + "\n"


def _commented_yaml(model: BaseModel, depth: int = 0) -> list[str]:
    pad = "  " * depth
    values = model.model_dump(mode="json")
    lines = []
    for name, info in type(model).model_fields.items():
        if info.description:
            lines.append(f"{pad}# {info.description}")
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            lines.append(f"{pad}{name}:")
            lines.extend(_commented_yaml(value, depth + 1))
        else:
            text = yaml.safe_dump(values[name], default_flow_style=True, width=1000).strip()
            lines.append(f"{pad}{name}: {text.removesuffix('...').strip()}")
    return lines


@dataclass
class SlamResult:
    """What a run produced (the same content as its outputs folder).

    Attributes:
        out_dir: the outputs folder.
        poses: (M, 4, 4) optimised ``T_world_sensor`` of every frame processed.
        odometry_poses: (M, 4, 4) front-end poses of the same frames.
        stamps: (M,) seconds.
        keyframe_frames: frame index of each keyframe id.
        constraints: every loop candidate verified (accepted and rejected).
        summary: the content of summary.json.
        closer: the loop closer, holding the map.
    """

    out_dir: Path
    poses: np.ndarray
    odometry_poses: np.ndarray
    stamps: np.ndarray
    keyframe_frames: list[int]
    constraints: list[LoopConstraint]
    summary: dict
    closer: LoopCloser

    @property
    def accepted_loops(self) -> list[LoopConstraint]:
        return [c for c in self.constraints if c.accepted]


# ---------------------------------------------------------------------------------------------- descriptors
def resolve_descriptor(descriptor: str | None, weights: str | os.PathLike[str] | None) -> tuple[str, str | None]:
    """(name or checkpoint path for ``load_descriptor``, notice to print or None).

    No descriptor named: Scan Context. The shipped MinkUNeXt-SI weights come from a short CPU run and retrieve
    worse than Scan Context (docs/model_card.md), so MinkUNeXt-SI is used only when asked for by name or when
    ``weights`` is given.
    """
    from loopclosure.descriptor import DEFAULT_WEIGHTS

    if descriptor is not None and descriptor not in DESCRIPTOR_NAMES:
        raise ConfigError(f"unknown descriptor {descriptor!r}; expected one of {', '.join(DESCRIPTOR_NAMES)}")
    if weights is not None:
        if descriptor == "scancontext":
            raise ConfigError("--weights is for minkunext-si; scancontext has no weights")
        if not Path(weights).is_file():
            raise ConfigError("weights file does not exist", path=weights)
        return str(weights), None
    if descriptor == "minkunext-si":
        if not DEFAULT_WEIGHTS.is_file():
            raise ConfigError(f"no default MinkUNeXt-SI weights at {DEFAULT_WEIGHTS}; pass --weights PATH")
        return "minkunext-si", None
    return "scancontext", None


# ---------------------------------------------------------------------------------------------- timing
class StageTimer:
    """Wall time and call count per pipeline stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def state(self) -> tuple[dict[str, float], dict[str, int]]:
        return dict(self.seconds), dict(self.calls)

    def merge(self, state: tuple[dict[str, float], dict[str, int]]) -> None:
        """Add the stages timed by another timer (another process's)."""
        seconds, calls = state
        for stage, value in seconds.items():
            self.seconds[stage] += value
            self.calls[stage] += calls[stage]

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start
            self.calls[stage] += 1

    def wrap(self, owner: object, method: str, stage: str) -> None:
        """Time every call of ``owner.method`` (an instance attribute shadows the bound method)."""
        inner = getattr(owner, method)

        def timed(*args, **kwargs):
            with self(stage):
                return inner(*args, **kwargs)

        setattr(owner, method, timed)

    def report(self) -> dict[str, dict[str, float]]:
        """stage -> total_s, calls, ms_per_call, hz (calls per second of that stage's own time)."""
        out = {}
        for stage, seconds in self.seconds.items():
            calls = self.calls[stage]
            out[stage] = {
                "total_s": seconds,
                "calls": calls,
                "ms_per_call": 1000.0 * seconds / calls if calls else float("nan"),
                "hz": calls / seconds if seconds > 0 else float("nan"),
            }
        return out


class TimedDescriptor:
    """A descriptor whose ``describe`` calls are timed; everything else is the wrapped descriptor's."""

    def __init__(self, inner, timer: StageTimer, stage: str = "descriptor"):
        self._inner, self._timer, self._stage = inner, timer, stage

    def describe(self, *args, **kwargs):
        with self._timer(self._stage):
            return self._inner.describe(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


# ---------------------------------------------------------------------------------------------- reading
def _process_context():
    # Fork where the platform can: spawning would re-run a caller's unguarded script.
    return get_context("fork" if "fork" in get_all_start_methods() else "spawn")


def iter_frames(sequence: Sequence, count: int, workers: int = 0) -> Iterator[tuple[int, Frame | DataError]]:
    """(index, frame) in order, or (index, error) for a frame the reader cannot produce.

    With ``workers`` > 0, frames are read in that many worker processes a few frames ahead (a simulator
    renders there while the pipeline works on the previous frame).
    """
    if workers == 0:
        for index in range(count):
            try:
                yield index, sequence[index]
            except DataError as err:
                yield index, err
        return
    ahead = 3 * workers
    with ProcessPoolExecutor(max_workers=workers, mp_context=_process_context()) as pool:
        pending: dict[int, Future] = {}
        try:
            for index in range(count):
                for nxt in range(index, min(count, index + ahead + 1)):
                    if nxt not in pending:
                        pending[nxt] = pool.submit(sequence.__getitem__, nxt)
                try:
                    yield index, pending.pop(index).result()
                except DataError as err:
                    yield index, err
        finally:
            for future in pending.values():
                future.cancel()


# ---------------------------------------------------------------------------------------------- odometry
def odometry_steps(sequence: Sequence, count: int, config: SlamConfig, timer: StageTimer) -> Iterator[OdometryStep]:
    """The front end's step of each of the first ``count`` frames, in order, with KISS-ICP in this process."""
    frontend = Frontend(sequence.sensor, config.frontend)
    workers = config.read_workers
    if workers is None:
        workers = 1 if getattr(sequence, "slow_reads", False) else 0
    with closing(iter_frames(sequence, count, workers)) as frames:
        while True:
            with timer("read"):
                item = next(frames, None)
            if item is None:
                return
            index, frame = item
            with timer("odometry"):
                if isinstance(frame, DataError):
                    step = frontend.skip(index, float(sequence.stamps[index]), str(frame))
                else:
                    step = frontend.register(frame)
            yield step


def odometry_steps_in_process(
    sequence: Sequence, count: int, config: SlamConfig, timer: StageTimer
) -> Iterator[OdometryStep]:
    """`odometry_steps` from a child process that runs up to ``config.odometry_backlog`` frames ahead.

    KISS-ICP holds the GIL while it registers a scan, so a thread would not overlap it with the loop closer; a
    process does. The steps are the same as in-process ones (the front end never hears from the back end).
    Skipped-frame warnings are re-issued here, and the child's read / odometry times are merged into ``timer``.
    """
    context = _process_context()
    messages = context.Queue(maxsize=config.odometry_backlog)
    stop = context.Event()
    child = context.Process(
        target=_odometry_child, args=(sequence, count, config, messages, stop), name="odometry", daemon=False
    )
    child.start()
    try:
        while True:
            with timer("odometry_wait"):
                kind, payload = _next_message(messages, child)
            if kind == "done":
                timer.merge(payload)
                return
            if kind == "error":
                raise payload
            if payload.skipped:
                warn_skipped(payload.frame_index, payload.reason)
            yield payload
    finally:
        _stop_child(child, messages, stop)


def _odometry_child(sequence: Sequence, count: int, config: SlamConfig, messages, stop) -> None:
    # Ctrl-C reaches the whole process group: the parent handles it and sets ``stop``.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    warnings.simplefilter("ignore", SkippedFrameWarning)
    timer = StageTimer()
    try:
        for step in odometry_steps(sequence, count, config, timer):
            if not _put(messages, ("step", step), stop):
                return
        _put(messages, ("done", timer.state()), stop)
    except BaseException as err:
        _put(messages, ("error", _picklable(err)), stop)


def _put(messages, item, stop) -> bool:
    while not stop.is_set():
        try:
            messages.put(item, timeout=0.2)
            return True
        except queue.Full:
            continue
    return False


def _picklable(err: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:
        return RuntimeError(f"{type(err).__name__}: {err}")


def _next_message(messages, child):
    while True:
        try:
            return messages.get(timeout=1.0)
        except queue.Empty:
            if not child.is_alive():
                try:  # what it sent just before it ended may still be in the pipe
                    return messages.get(timeout=1.0)
                except queue.Empty:
                    raise RuntimeError(
                        f"the odometry process ended without a result (exit code {child.exitcode})"
                    ) from None


def _stop_child(child, messages, stop, timeout_s: float = 30.0) -> None:
    """Tell the child to stop and wait for it, reading what it still sends (a child blocked on a full queue
    could not exit otherwise); a child still busy after ``timeout_s`` (a long render) is terminated."""
    stop.set()
    deadline = time.monotonic() + timeout_s
    while child.is_alive() and time.monotonic() < deadline:
        try:
            messages.get(timeout=0.1)
        except queue.Empty:
            pass
    if child.is_alive():
        child.terminate()
    child.join()


# ---------------------------------------------------------------------------------------------- the run
@dataclass
class SlamRun:
    """The state of one SLAM run; `step` per frame, then `finish`."""

    sequence: Sequence
    config: SlamConfig
    descriptor: object
    out_dir: Path
    timer: StageTimer = field(default_factory=StageTimer)
    stamps: list[float] = field(default_factory=list)
    keyframe_frames: list[int] = field(default_factory=list)
    map_clouds: list[tuple[np.ndarray, np.ndarray | None]] = field(default_factory=list)
    odometry_poses: list[np.ndarray] = field(default_factory=list)
    skipped: list[tuple[int, str]] = field(default_factory=list)
    interrupted: str | None = None

    def __post_init__(self) -> None:
        self.closer = LoopCloser(
            TimedDescriptor(self.descriptor, self.timer), self.config.loop_closer, sensor=self.sequence.sensor
        )
        self.timer.wrap(self.closer.verifier, "voxelize", "icp_preparation")
        self.timer.wrap(self.closer.verifier, "verify", "verification")
        self.timer.wrap(self.closer.graph, "add_keyframe", "pose_graph")
        self.timer.wrap(self.closer.graph, "add_loop", "pose_graph")
        self.started = time.perf_counter()

    def step(self, step: OdometryStep) -> None:
        """Take the front end's step of the next frame; a keyframe goes to the loop closer."""
        self.stamps.append(step.stamp)
        self.odometry_poses.append(step.pose)
        if step.skipped:
            self.skipped.append((step.frame_index, step.reason))
        key = step.keyframe
        if key is None:
            return
        with self.timer("loop_closure"):
            self.closer.add_keyframe(
                len(self.keyframe_frames),
                key.points,
                key.intensity,
                key.pose,
                stamp=key.stamp,
                frame_index=step.frame_index,
            )
        self.keyframe_frames.append(step.frame_index)
        intensity = None if key.cloud_ds_intensity is None else key.cloud_ds_intensity.astype(np.float32)
        self.map_clouds.append((key.cloud_ds.astype(np.float32), intensity))

    def finish(self) -> SlamResult:
        from loopclosure.outputs import write_outputs

        odometry = np.stack(self.odometry_poses) if self.odometry_poses else np.zeros((0, 4, 4))
        stamps = np.asarray(self.stamps, dtype=np.float64)
        with self.timer("final_optimisation"):
            if self.keyframe_frames:
                self.closer.graph.optimize(iterations=self.config.final_iterations)
                poses = self.closer.graph.interpolate(stamps, odometry)
            else:
                poses = odometry.copy()
        wall = time.perf_counter() - self.started
        result = SlamResult(
            out_dir=self.out_dir,
            poses=poses,
            odometry_poses=odometry,
            stamps=stamps,
            keyframe_frames=list(self.keyframe_frames),
            constraints=list(self.closer.constraints),
            summary={},
            closer=self.closer,
        )
        result.summary = self.summary(result, wall)
        with self.timer("outputs"):
            write_outputs(self, result)
        return result

    def summary(self, result: SlamResult, wall_s: float) -> dict:
        from loopclosure.outputs import loop_ground_truth_errors, trajectory_metrics

        frames = len(result.poses)
        timings = self.timer.report()
        if "loop_closure" in timings:
            inner = ("descriptor", "icp_preparation", "verification", "pose_graph")
            nested = sum(timings.get(s, {}).get("total_s", 0.0) for s in inner)
            retrieval = max(0.0, timings["loop_closure"]["total_s"] - nested)
            calls = timings["loop_closure"]["calls"]
            timings["retrieval"] = {
                "total_s": retrieval,
                "calls": calls,
                "ms_per_call": 1000.0 * retrieval / calls,
                "hz": calls / retrieval if retrieval > 0 else float("nan"),
            }
        accepted = result.accepted_loops
        summary = {
            "sequence": getattr(self.sequence, "uri", "") or self.sequence.name,
            "sensor": self.sequence.sensor.name,
            "descriptor": self.descriptor.name,
            "frames": frames,
            "frames_in_sequence": len(self.sequence),
            "frames_skipped": len(self.skipped),
            "skipped": [{"frame": i, "reason": r} for i, r in self.skipped],
            "keyframes": len(self.keyframe_frames),
            "candidates": len(result.constraints),
            "loops_accepted": len(accepted),
            "loops_rejected": len(result.constraints) - len(accepted),
            "interrupted": self.interrupted,
            "wall_s": wall_s,
            "fps": frames / wall_s if wall_s > 0 else float("nan"),
            "timings": timings,
        }
        gt = self._ground_truth(frames)
        if gt is not None:
            summary["metrics"] = trajectory_metrics(gt, result.odometry_poses, result.poses)
            errors = loop_ground_truth_errors(gt, accepted, self.keyframe_frames)
            summary["loops_false"] = int(sum(e["translation_m"] > self.config.output.false_loop_m for e in errors))
            summary["loop_errors"] = errors
        return summary

    def _ground_truth(self, frames: int) -> np.ndarray | None:
        """Ground truth of the processed frames, re-expressed in the first frame (like the estimates)."""
        gt = self.sequence.gt_poses
        if gt is None or frames == 0:
            return None
        gt = np.asarray(gt[:frames])
        return invert(gt[0]) @ gt


def run_slam(
    sequence: Sequence | str,
    config: SlamConfig | None = None,
    out_dir: str | os.PathLike[str] = "results",
    descriptor: str | None = None,
    weights: str | os.PathLike[str] | None = None,
    progress: bool = True,
    max_frames: int | None = None,
) -> SlamResult:
    """Run SLAM with loop closure on a sequence (object or URI) and write the outputs folder.

    Args:
        descriptor: ``"minkunext-si"`` or ``"scancontext"``; None picks Scan Context (see `resolve_descriptor`).
        weights: a MinkUNeXt-SI checkpoint.
        max_frames: process only the first N frames.
    """
    from loopclosure.descriptor import load_descriptor
    from loopclosure.progress import progress_bar
    from odometry.datasets import open_sequence

    config = config or SlamConfig()
    if isinstance(sequence, str):
        sequence = open_sequence(sequence)
    name, notice = resolve_descriptor(descriptor, weights)
    if notice:
        warnings.warn(notice, stacklevel=2)
    run = SlamRun(sequence, config, load_descriptor(name, sensor=sequence.sensor), Path(out_dir))
    count = len(sequence) if max_frames is None else min(max_frames, len(sequence))
    try:
        with (
            progress_bar(transient=not progress) as bar,
            closing(_odometry(sequence, count, config, run.timer)) as steps,
            torch_threads(config.descriptor_threads),
        ):
            task = bar.add_task("slam", total=count, unit="frames", visible=progress)
            for step in steps:
                run.step(step)
                bar.advance(task)
    except BaseException as err:
        run.interrupted = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        try:
            run.finish()
        except Exception as write_err:  # the original error is the one to report
            warnings.warn(f"writing the partial outputs failed: {write_err}", stacklevel=2)
        raise
    return run.finish()


# ---------------------------------------------------------------------------------------------- localisation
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
    from loopclosure.outputs import write_localization
    from loopclosure.progress import progress_bar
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
        closing(_odometry(sequence, count, config, StageTimer())) as steps,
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


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` for the block, then restored. Nothing to do when torch was
    never imported (a descriptor without a network) or ``threads`` is None."""
    torch = sys.modules.get("torch")
    if threads is None or torch is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _odometry(sequence: Sequence, count: int, config: SlamConfig, timer: StageTimer) -> Iterator[OdometryStep]:
    stream = odometry_steps_in_process if config.odometry_process else odometry_steps
    return stream(sequence, count, config, timer)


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
