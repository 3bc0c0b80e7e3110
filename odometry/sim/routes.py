"""Vehicle trajectories: a drive planned over the street grid, or a recorded trajectory replayed.

Both give the sensor pose at any time (`pose_at`), so the simulator can place each column of a sweep at its
own firing time. A planned drive keeps to the right lane, rounds the corners, slows down for turns, and
carries the small pitch, roll and heave of a real car (terrain, braking, road roughness).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from odometry.base.errors import ConfigError
from odometry.base.geometry import interpolate_poses
from odometry.sim.layout import Terrain, TownLayout
from odometry.sim.sensors import MOUNT_HEIGHT_M


@dataclass(frozen=True)
class DriveStyle:
    """How the simulated driver drives. Defaults: an urban drive like KITTI's.

    Attributes:
        cruise_mps: range of cruise speeds, drawn per street.
        accel_mps2 / brake_mps2: longitudinal limits.
        lateral_accel_mps2: speed in a turn of radius R is at most sqrt(a * R).
        corner_radius_m: radius of the rounded corners.
        revisit_after: fraction of the route after which the driver prefers streets already driven.
    """

    cruise_mps: tuple[float, float] = (9.0, 12.5)
    accel_mps2: float = 1.5
    brake_mps2: float = 2.0
    lateral_accel_mps2: float = 3.0
    corner_radius_m: float = 10.0
    revisit_after: float = 0.45


Node = tuple[int, int]


def _neighbours(layout: TownLayout, node: Node) -> list[Node]:
    """Inner junctions next to ``node`` (the outer streets have buildings on one side only)."""
    nx, ny = layout.shape
    out = []
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        i, j = node[0] + di, node[1] + dj
        if 1 <= i <= nx - 2 and 1 <= j <= ny - 2:
            out.append((i, j))
    return out


def _edge_length(layout: TownLayout, a: Node, b: Node) -> float:
    return float(np.linalg.norm(layout.node(*b) - layout.node(*a)))


def _random_walk(layout, walk: list[Node], until_m: float, travelled: float, rng, prefer_seen: bool, seen: set):
    """Extend ``walk`` (never a U-turn) until ``travelled`` reaches ``until_m``; returns the new length."""
    while travelled < until_m:
        here, previous = walk[-1], (walk[-2] if len(walk) > 1 else None)
        options = [n for n in _neighbours(layout, here) if n != previous]
        weights = []
        for option in options:
            known = frozenset((here, option)) in seen
            weight = (4.0 if known else 1.0) if prefer_seen else (0.1 if known else 3.0)
            if previous is not None and np.all(np.subtract(option, here) == np.subtract(here, previous)):
                weight *= 2.5  # going straight on is the most common choice
            weights.append(weight)
        nxt = options[int(rng.choice(len(options), p=np.asarray(weights) / np.sum(weights)))]
        seen.add(frozenset((here, nxt)))
        travelled += _edge_length(layout, here, nxt)
        walk.append(nxt)
    return travelled


def _path_without_uturn(layout, start: Node, previous: Node, goal: Node, not_from: Node) -> list[Node] | None:
    """Fewest-edges path from ``start`` (arrived from ``previous``) to ``goal``, not arriving from ``not_from``."""
    from collections import deque

    queue = deque([(start, previous)])
    parent: dict[tuple[Node, Node], tuple[Node, Node] | None] = {(start, previous): None}
    while queue:
        state = queue.popleft()
        node, prev = state
        if node == goal and prev != not_from and state != (start, previous):
            path = []
            while state is not None:
                path.append(state[0])
                state = parent[state]
            return path[::-1]
        for nxt in _neighbours(layout, node):
            if nxt != prev and (nxt, node) not in parent:
                parent[(nxt, node)] = state
                queue.append((nxt, node))
    return None


def plan_walk(layout: TownLayout, length_m: float, rng: np.random.Generator, style: DriveStyle) -> list[Node]:
    """Junctions of a drive of at least ``length_m`` over the inner streets of the grid (never a U-turn).

    Explore new streets for ``revisit_after`` of the length, drive back to a junction seen early on, then
    retrace the first part of the drive backwards (revisits in the opposite direction), and go on
    preferring known streets (revisits in the same direction).
    """
    nx, ny = layout.shape
    if nx < 4 or ny < 4:
        raise ConfigError("the street grid needs at least 4 x 4 streets")
    inner = [(i, j) for i in range(1, nx - 1) for j in range(1, ny - 1)]
    walk = [inner[len(inner) // 2]]
    seen: set[frozenset[Node]] = set()
    travelled = _random_walk(layout, walk, style.revisit_after * length_m, 0.0, rng, False, seen)
    if travelled < length_m and len(walk) >= 4:
        target = max(len(walk) // 3, 1)
        back = _path_without_uturn(layout, walk[-1], walk[-2], walk[target], walk[target - 1])
        if back is not None:
            retrace = back[1:] + walk[target - 1 :: -1]
            for node in retrace:
                if travelled >= length_m:
                    break
                travelled += _edge_length(layout, walk[-1], node)
                seen.add(frozenset((walk[-1], node)))
                walk.append(node)
    _random_walk(layout, walk, length_m, travelled, rng, True, seen)
    return walk


def _left(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def lane_path(points: np.ndarray, lane_offset: float, radius: float, step: float = 0.25):
    """Right-lane path through the junction ``points`` with rounded corners.

    Returns (xy (M, 2), curvature (M,), edge (M,) index of the walk edge each sample belongs to).
    """
    dirs = np.diff(points, axis=0)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Offset corner of each junction (the meeting point of the two offset lane lines).
    corners = [points[0] - lane_offset * _left(dirs[0])]
    for k in range(1, len(points) - 1):
        u, w = dirs[k - 1], dirs[k]
        corners.append(points[k] - lane_offset * (_left(u) if np.dot(u, w) > 0.5 else _left(u) + _left(w)))
    corners.append(points[-1] - lane_offset * _left(dirs[-1]))

    xy, curvature, edge = [], [], []
    cursor = corners[0]
    for k in range(len(dirs)):
        u = dirs[k]
        end = corners[k + 1]
        turn = k + 1 < len(dirs) and np.dot(u, dirs[k + 1]) < 0.5
        stop = end - radius * u if turn else end
        length = float(np.dot(stop - cursor, u))
        n = max(int(np.ceil(length / step)), 1)
        xy.append(cursor + np.linspace(0.0, length, n, endpoint=False)[:, None] * u)
        curvature.append(np.zeros(n))
        edge.append(np.full(n, k))
        cursor = stop
        if turn:
            w = dirs[k + 1]
            side = 1.0 if u[0] * w[1] - u[1] * w[0] > 0 else -1.0  # +1 left turn
            center = stop + side * radius * _left(u)
            a0 = np.arctan2(*(stop - center)[::-1])
            n = max(int(np.ceil(radius * np.pi / 2 / step)), 2)
            angles = a0 + side * np.linspace(0.0, np.pi / 2, n, endpoint=False)
            xy.append(center + radius * np.column_stack([np.cos(angles), np.sin(angles)]))
            curvature.append(np.full(n, side / radius))
            edge.append(np.full(n, k))
            cursor = end + radius * w
    xy.append(cursor[None])
    curvature.append(np.zeros(1))
    edge.append(np.full(1, len(dirs) - 1))
    return np.concatenate(xy), np.concatenate(curvature), np.concatenate(edge)


def speed_profile(ds: np.ndarray, curvature: np.ndarray, cruise: np.ndarray, style: DriveStyle) -> np.ndarray:
    """Speed at each sample: cruise on straights, sqrt(a_lat R) in turns, within the accel/brake limits,
    starting from standstill."""
    vmax = np.minimum(cruise, np.sqrt(style.lateral_accel_mps2 / np.maximum(np.abs(curvature), 1e-6)))
    v = vmax.copy()
    v[0] = 0.0
    for k in range(1, len(v)):
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2.0 * style.accel_mps2 * ds[k - 1]))
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2.0 * style.brake_mps2 * ds[k]))
    v[0] = 0.0
    return v


class Route(ABC):
    """A trajectory: ``pose_at(times)`` gives (T, 4, 4) sensor poses for times in [0, duration]."""

    duration: float

    @abstractmethod
    def pose_at(self, times: np.ndarray) -> np.ndarray: ...

    def xy_samples(self) -> np.ndarray:
        """(N, 2) positions along the route, three per second (to decide which blocks to build)."""
        times = np.linspace(0.0, self.duration, max(int(self.duration * 3), 2))
        return self.pose_at(times)[:, :2, 3]


class DrivenRoute(Route):
    """A planned drive: lane path, speed profile, and the car body's motion on the terrain."""

    def __init__(self, xy, curvature, cruise, terrain: Terrain, style: DriveStyle, rng: np.random.Generator):
        ds = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        speed = speed_profile(ds, curvature, cruise, style)
        dt = 2.0 * ds / np.maximum(speed[:-1] + speed[1:], 1e-6)
        self.t = np.concatenate([[0.0], np.cumsum(dt)])
        self.s = np.concatenate([[0.0], np.cumsum(ds)])
        self.xy = xy
        self.speed = speed
        # Acceleration on the route grid, so that the pitch it causes is a function of time alone.
        self._accel = np.gradient(speed, self.t) if len(self.t) > 1 else np.zeros_like(speed)
        tangent = np.gradient(xy, axis=0)
        self.yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        self.terrain = terrain
        self.duration = float(self.t[-1])
        # Seeded body motion: lane wander, suspension pitch/roll/heave (frequencies in Hz, amplitudes in deg/m).
        self._wander = rng.uniform(0.0, 2 * np.pi, 2)
        self._vib_freq = np.array([1.3, 2.9, 7.1])
        self._vib_phase = rng.uniform(0.0, 2 * np.pi, (3, 3))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose_at(self, times: np.ndarray) -> np.ndarray:
        times = np.clip(np.asarray(times, dtype=np.float64), 0.0, self.duration)
        s = np.interp(times, self.t, self.s)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        yaw = np.interp(s, self.s, self.yaw)
        speed = np.interp(times, self.t, self.speed)
        forward = np.column_stack([np.cos(yaw), np.sin(yaw)])
        left = np.column_stack([-forward[:, 1], forward[:, 0]])
        wander = 0.2 * np.sin(2 * np.pi * s / 80.0 + self._wander[0]) + 0.08 * np.sin(
            2 * np.pi * s / 23.0 + self._wander[1]
        )
        x, y = x + wander * left[:, 0], y + wander * left[:, 1]
        grad = self.terrain.gradient(x, y)
        pitch = -np.arctan(np.einsum("ij,ij->i", grad, forward))
        roll = np.arctan(np.einsum("ij,ij->i", grad, left))
        accel = np.interp(times, self.t, self._accel)
        shake = np.sin(2 * np.pi * np.outer(times, self._vib_freq)[..., None] + self._vib_phase)  # (T, 3 freq, 3 axes)
        shake = (shake * np.array([1.0, 0.5, 0.25])[None, :, None]).sum(axis=1) * np.clip(speed / 10.0, 0.0, 1.5)[
            :, None
        ]
        pitch = pitch + np.deg2rad(0.25 * shake[:, 0] + 0.35 * np.clip(accel, -3, 3))  # nose dips when braking
        roll = roll + np.deg2rad(0.2 * shake[:, 1])
        z = self.terrain.height(x, y) + MOUNT_HEIGHT_M + 0.01 * shake[:, 2]
        poses = np.repeat(np.eye(4)[None], len(times), axis=0)
        poses[:, :3, :3] = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
        poses[:, :3, 3] = np.column_stack([x, y, z])
        return poses


def drive_through(
    layout: TownLayout,
    length_m: float,
    rng: np.random.Generator,
    style: DriveStyle = DriveStyle(),
    reverse: bool = False,
    lane_shift_m: float = 0.0,
    driver: np.random.Generator | None = None,
):
    """A route of exactly ``length_m`` over the town's streets (see `plan_walk`).

    The walk always comes from ``rng``; the rest makes other drives of the same walk:

    - ``reverse``: the same streets from the route's end back to its start, in the lane of that direction
      (on a two-lane street, ``2 * lane_offset_m`` to the side of the forward drive).
    - ``lane_shift_m``: the driving line that far left of the lane's centre (3.5: the next lane over).
    - ``driver``: the random numbers of the speeds, lane wander and body motion (default: ``rng``, after the
      walk), so that another driver can drive the same walk.
    """
    if not length_m > 0:
        raise ConfigError(f"route length must be positive, got {length_m}")
    walk = plan_walk(layout, length_m + 30.0, rng, style)
    driver = rng if driver is None else driver
    points = np.array([layout.node(*n) for n in walk])
    offset = layout.style.lane_offset_m - lane_shift_m
    xy, curvature, edge = lane_path(points, offset, style.corner_radius_m)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    keep = s <= length_m
    street_speed = driver.uniform(*style.cruise_mps, len(walk))  # one cruise speed per street of the walk
    xy, curvature, edge = xy[keep], curvature[keep], edge[keep]
    if reverse:
        xy, curvature, edge = _backwards(points, xy[-1], int(edge[-1]), offset, style.corner_radius_m)
    return DrivenRoute(xy, curvature, street_speed[edge], layout.terrain, style, driver)


def _backwards(points: np.ndarray, end: np.ndarray, last_edge: int, lane_offset: float, radius: float):
    """Lane path from ``end`` (on walk edge ``last_edge``) back to the walk's start, with the edges numbered
    as in the forward walk (so each street keeps its cruise speed)."""
    back = points[: last_edge + 2][::-1]
    xy, curvature, edge = lane_path(back, lane_offset, radius)
    direction = (back[1] - back[0]) / np.linalg.norm(back[1] - back[0])
    # Along-track positions do not depend on the lane, so the forward end marks where to start.
    keep = (edge > 0) | ((xy - back[0]) @ direction >= (end - back[0]) @ direction)
    return xy[keep], curvature[keep], last_edge - edge[keep]


class RecordedRoute(Route):
    """A given trajectory (stamps, poses), interpolated in SE(3) between its samples."""

    def __init__(self, stamps: np.ndarray, poses: np.ndarray):
        self.stamps = np.asarray(stamps, dtype=np.float64) - float(stamps[0])
        self.poses = poses
        self.duration = float(self.stamps[-1])

    def pose_at(self, times: np.ndarray) -> np.ndarray:
        return interpolate_poses(self.stamps, self.poses, np.asarray(times, dtype=np.float64))
