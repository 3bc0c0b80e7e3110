"""A tiny synthetic world for loop-closure tests: a ground plane and box buildings beside a square route.

Scans are the world points within ``radius`` of the sensor (no occlusion), in the sensor frame, with range
noise. Small and deterministic (seeded) so that tests stay fast and need no simulator.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from odometry.base.geometry import invert, transform_points, yaw_pose

GROUND_Z_OFFSET = 1.8  # the sensor rides this high above the ground plane


def box_surface(centre, size, spacing: float = 0.5) -> np.ndarray:
    """Points on the four walls and the roof of an axis-aligned box from z = 0 up to its height."""
    (cx, cy), (sx, sy, sz) = centre, size
    faces = []
    for x in (cx - sx / 2, cx + sx / 2):
        y, z = np.meshgrid(np.arange(cy - sy / 2, cy + sy / 2, spacing), np.arange(0, sz, spacing))
        faces.append(np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()]))
    for y in (cy - sy / 2, cy + sy / 2):
        x, z = np.meshgrid(np.arange(cx - sx / 2, cx + sx / 2, spacing), np.arange(0, sz, spacing))
        faces.append(np.column_stack([x.ravel(), np.full(x.size, y), z.ravel()]))
    x, y = np.meshgrid(np.arange(cx - sx / 2, cx + sx / 2, spacing), np.arange(cy - sy / 2, cy + sy / 2, spacing))
    faces.append(np.column_stack([x.ravel(), y.ravel(), np.full(x.size, sz)]))
    return np.concatenate(faces)


def world(seed: int = 0, side: float = 32.0, boxes: int = 30) -> np.ndarray:
    """(N, 3) world points around a square route with corners (0, 0) and (side, side)."""
    rng = np.random.default_rng(seed)
    parts = []
    placed = 0
    while placed < boxes:
        centre = rng.uniform(-20, side + 20, size=2)
        size = (rng.uniform(2, 8), rng.uniform(2, 8), rng.uniform(2, 12))
        # keep a 6 m corridor free along the route (the square's edges)
        near_x = min(abs(centre[0]), abs(centre[0] - side)) < 6 + size[0] / 2
        near_y = min(abs(centre[1]), abs(centre[1] - side)) < 6 + size[1] / 2
        inside_x = -6 < centre[0] < side + 6
        inside_y = -6 < centre[1] < side + 6
        if (near_x and inside_y) or (near_y and inside_x):
            continue
        parts.append(box_surface(centre, size) - [0.0, 0.0, GROUND_Z_OFFSET])
        placed += 1
    gx, gy = np.meshgrid(np.arange(-30, side + 30, 1.0), np.arange(-30, side + 30, 1.0))
    ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.02, gx.size) - GROUND_Z_OFFSET])
    parts.append(ground)
    return np.concatenate(parts)


def square_route(side: float = 32.0, step: float = 4.0, laps: float = 1.25) -> np.ndarray:
    """(M, 4, 4) sensor poses at z = 0 (1.8 m above the ground) driving counter-clockwise around the square."""
    poses = []
    per_side = int(round(side / step))
    total = int(round(4 * per_side * laps))
    pose = np.eye(4)
    for k in range(total + 1):
        poses.append(pose.copy())
        pose = pose @ yaw_pose(0.0, [step, 0.0, 0.0])
        if (k + 1) % per_side == 0:
            pose = pose @ yaw_pose(np.pi / 2)
    return np.array(poses)


def scan(
    world_points: np.ndarray,
    pose: np.ndarray,
    rng: np.random.Generator,
    radius: float = 25.0,
    ground_radius: float = 12.0,
) -> np.ndarray:
    """World points within ``radius`` of the sensor, in the sensor frame, with 2 cm noise.

    Ground returns stop at ``ground_radius`` (grazing beams), as with a real spinning LiDAR; without that the
    ground would fill every Scan Context bin and make its ring key uninformative.
    """
    local = transform_points(invert(pose), world_points)
    reach = np.linalg.norm(local[:, :2], axis=1)
    ground = world_points[:, 2] < 0.1 - GROUND_Z_OFFSET
    near = local[(reach < radius) & (~ground | (reach < ground_radius))]
    return near + rng.normal(0, 0.02, near.shape)


def drifting_odometry(gt: np.ndarray, yaw_bias: float = 0.004, scale: float = 1.01, seed: int = 0) -> np.ndarray:
    """Odometry that integrates the true steps with a yaw bias (rad/step), a scale error and noise."""
    rng = np.random.default_rng(seed)
    odo = [gt[0].copy()]
    for a, b in zip(gt[:-1], gt[1:], strict=True):
        step = invert(a) @ b
        step[:3, 3] *= scale
        odo.append(odo[-1] @ step @ yaw_pose(yaw_bias + rng.normal(0, 0.001)))
    return np.array(odo)


def ate(gt: np.ndarray, est: np.ndarray) -> float:
    """Translation RMSE without alignment (both trajectories start at the same pose)."""
    return float(np.sqrt(np.mean(np.sum((gt[:, :3, 3] - est[:, :3, 3]) ** 2, axis=1))))


@lru_cache(maxsize=4)
def drive(seed: int = 0, laps: float = 1.25) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """(ground truth, drifting odometry, scans) of laps around the synthetic square; cached across tests."""
    points, gt = world(seed), square_route(laps=laps)
    rng = np.random.default_rng(seed + 100)
    scans = tuple(scan(points, pose, rng) for pose in gt)
    return gt, drifting_odometry(gt, seed=seed), scans


@lru_cache(maxsize=2)
def closed_drive(seed: int = 0):
    """A LoopCloser (Scan Context, defaults) fed the drifting drive, its inputs and what each call returned."""
    from loopclosure.closer import LoopCloser

    gt, odo, scans = drive(seed)
    closer = LoopCloser("scancontext")
    returned = [
        closer.add_keyframe(i, points, None, pose, stamp=float(i))
        for i, (points, pose) in enumerate(zip(scans, odo, strict=True))
    ]
    return closer, gt, odo, scans, returned
