"""What loop closure could gain on a route: the pose graph fed a perfect loop at every true revisit.

A SLAM run's ATE after loop closure mixes two things: how many revisits the detector and the verifier turn
into loops, and how much the route lets loops correct at all (drift on a stretch that is never driven twice
stays, whatever the loop closer does). `perfect_loop_poses` measures the second alone: it rebuilds the run's
pose graph from its own keyframes and odometry (same noise models, same incremental insertion and consistency
test), and at every keyframe that revisits a place adds the loop a perfect detector and verifier would give:
to the nearest earlier keyframe within ``revisit_radius_m`` by the ground truth, outside the recent window,
with the ground-truth relative pose. The ATE of those poses is what the route lets loops correct: a run close
to it has little to gain from better loops. It is a reference, not a strict bound: a run's own loops carry the
verifier's (looser) information and may sit elsewhere, which can place it a little above or below. A run
with gravity factors (`loopclosure.gravity`) hands its keyframes' measured up over, so that its reference
graph holds the same attitude factors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopclosure.closer import WORLD_UP
from loopclosure.posegraph import PoseGraph, PoseGraphConfig
from odometry.base.errors import PoseMismatchError
from odometry.base.geometry import cumulative_distance, invert

#: Loop sigmas (rotation rad, then metres) of a perfect loop: tight enough that the loop holds, finite so that
#: the information stays well conditioned.
PERFECT_LOOP_SIGMAS = np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])


@dataclass(frozen=True)
class PerfectLoops:
    """Per-frame poses of the graph with perfect loops, and those loops as (match, query) keyframe ids.

    ``rejected`` are perfect loops the graph's consistency test turned down (drift beyond its chi2 gate).
    """

    poses: np.ndarray
    loops: list[tuple[int, int]]
    rejected: list[tuple[int, int]]


def true_revisits(
    positions: np.ndarray, travelled: np.ndarray, revisit_radius_m: float, exclude_recent_m: float
) -> list[tuple[int, int]]:
    """(match, query) for every query with an earlier position within ``revisit_radius_m`` that lies more
    than ``exclude_recent_m`` of ``travelled`` path before it: the nearest such one."""
    pairs = []
    for query in range(len(positions)):
        earlier = np.flatnonzero(travelled[:query] < travelled[query] - exclude_recent_m)
        if len(earlier) == 0:
            continue
        distance = np.linalg.norm(positions[earlier] - positions[query], axis=1)
        nearest = int(np.argmin(distance))
        if distance[nearest] <= revisit_radius_m:
            pairs.append((int(earlier[nearest]), query))
    return pairs


def perfect_loop_poses(
    gt: np.ndarray,
    odometry_poses: np.ndarray,
    stamps: np.ndarray,
    keyframe_frames: list[int],
    config: PoseGraphConfig | None = None,
    *,
    revisit_radius_m: float = 5.0,
    exclude_recent_m: float = 30.0,
    final_iterations: int = 10,
    gravity: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> PerfectLoops:
    """Poses of every frame after the pose graph of ``keyframe_frames`` got a perfect loop at each revisit.

    ``gt``, ``odometry_poses`` and ``stamps`` are per frame, in the same sensor frame; ``keyframe_frames`` the
    frame index of each keyframe id, as a SLAM run reports them. The radius default is an offset ICP
    verification handles; ``exclude_recent_m`` is the loop detector's default window. ``gravity``: keyframe id
    -> (measured up, its covariance) of the run, each an attitude factor as in the run's graph (whose
    ``config`` should then be the run's own, ``LoopCloser.graph.config``); the poses stay in the odometry's
    first frame.
    """
    gt, odometry_poses = np.asarray(gt, dtype=np.float64), np.asarray(odometry_poses, dtype=np.float64)
    if len(gt) != len(odometry_poses) or len(stamps) != len(odometry_poses):
        raise PoseMismatchError(
            f"{len(gt)} ground-truth poses, {len(odometry_poses)} odometry poses and {len(stamps)} stamps"
        )
    frames = np.asarray(keyframe_frames, dtype=np.int64)
    if len(frames) and (frames.min() < 0 or frames.max() >= len(gt)):
        raise PoseMismatchError(f"keyframe frames run to {frames.max()}, but there are {len(gt)} frames")
    travelled = cumulative_distance(gt)[frames]
    pairs = true_revisits(gt[frames, :3, 3], travelled, revisit_radius_m, exclude_recent_m)
    revisits = {query: match for match, query in pairs}
    information = np.diag(1.0 / PERFECT_LOOP_SIGMAS**2)
    graph = PoseGraph(config)
    loops, rejected = [], []
    for id, frame in enumerate(frames):
        graph.add_keyframe(id, odometry_poses[frame], float(stamps[frame]))
        if gravity and id in gravity:
            graph.add_gravity(id, *gravity[id], WORLD_UP)
        if id in revisits:
            match = revisits[id]
            T = invert(gt[frames[match]]) @ gt[frame]
            (loops if graph.add_loop(match, id, T, information) else rejected).append((match, id))
    graph.optimize(iterations=final_iterations)
    poses = graph.interpolate(stamps, odometry_poses)
    return PerfectLoops(odometry_poses[0] @ invert(poses[0]) @ poses, loops, rejected)
