"""``sim:trajectory?poses=FILE``: a town generated along a recorded trajectory.

The file is a KITTI pose file (12 values per line, 10 Hz) or a TUM trajectory (``stamp tx ty tz qx qy qz
qw``). KITTI ground truth is in the cam0 frame (x right, y down, z forward); with ``frame=auto`` (the default)
KITTI files are turned into a z-up vehicle frame (x forward, y left) by ``V = C @ P @ inv(C)`` with
``C`` the cam -> vehicle rotation, so the first pose stays the identity; TUM files are taken as z-up already
(``frame=cam`` or ``frame=zup`` overrides). The poses are used as the sensor poses: the road lies
`MOUNT_HEIGHT_M` below them.

The world is a street along the path: a road with lane markings under it (the path keeps to the right
lane), sidewalks, then buildings, trees, lamp posts, signs and parked cars on both sides wherever they
keep clear of every part of the road, so revisited stretches share one set of objects.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from odometry.base.errors import ConfigError, DataError, FileFormatError
from odometry.base.pose_files import read_trajectory
from odometry.sim.layout import TOWN
from odometry.sim.materials import Material
from odometry.sim.routes import RecordedRoute
from odometry.sim.scenarios import Plan, SimOptions
from odometry.sim.sensors import MOUNT_HEIGHT_M
from odometry.sim.world import (
    PAINT_LIFT_M,
    MeshBuilder,
    World,
    building,
    cars,
    quads,
    signs,
    street_lights,
    trees,
)

#: cam0 axes -> vehicle axes: x_vehicle = z_cam, y_vehicle = -x_cam, z_vehicle = -y_cam.
CAM_TO_VEHICLE = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

ROAD_HALF_M = TOWN.road_half_width_m
SIDEWALK_M = TOWN.sidewalk_m
LANE_M = TOWN.lane_offset_m
CORRIDOR_M = 90.0


class PathTerrain:
    """Ground height near a path: inverse-distance blend of the road heights at the nearest path samples."""

    def __init__(self, xy: np.ndarray, z: np.ndarray):
        self.tree = cKDTree(xy)
        self.z = z

    def height(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        k = min(8, len(self.z))
        dist, idx = self.tree.query(np.column_stack([x.ravel(), y.ravel()]), k=k)
        dist, idx = dist.reshape(-1, k), idx.reshape(-1, k)
        weights = 1.0 / (dist + 5.0) ** 2
        return ((self.z[idx] * weights).sum(axis=1) / weights.sum(axis=1)).reshape(x.shape)


def load_poses(path: str, fmt: str = "auto", frame: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """(stamps, z-up poses) from a KITTI or TUM file; `DataError` for a missing or malformed file (the reader
    checks that stamps increase and rotations are rotations)."""
    if not Path(path).is_file():
        raise FileFormatError("trajectory file does not exist or is not readable", path=path)
    if fmt not in {"auto", "kitti", "tum"}:
        raise ConfigError(f"format={fmt!r}: expected auto, kitti or tum")
    if frame not in {"auto", "cam", "zup"}:
        raise ConfigError(f"frame={frame!r}: expected auto, cam or zup")
    stamps, poses = read_trajectory(path, fmt)
    kitti = stamps is None
    if stamps is None:
        stamps = np.arange(len(poses)) * 0.1
    if len(poses) < 2:
        raise DataError("a trajectory needs at least two poses", path=path)
    if frame == "cam" or (frame == "auto" and kitti):
        poses = CAM_TO_VEHICLE @ poses @ np.linalg.inv(CAM_TO_VEHICLE)
    return stamps - stamps[0], poses


def _road_samples(route: RecordedRoute, spacing: float = 2.0):
    """Path resampled every ``spacing`` metres: (xy (N, 2) of the road centre, tangent (N, 2), ground z)."""
    times = np.linspace(0.0, route.duration, max(int(route.duration * 20), 2))
    poses = route.pose_at(times)
    xy = poses[:, :2, 3]
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    if s[-1] < spacing:
        raise DataError(f"trajectory covers only {s[-1]:.1f} m; the simulator needs a drive")
    grid = np.arange(0.0, s[-1], spacing)
    moving = np.concatenate([[True], step > 1e-6])
    x = np.interp(grid, s[moving], xy[moving, 0])
    y = np.interp(grid, s[moving], xy[moving, 1])
    z = np.interp(grid, s[moving], poses[moving, 2, 3]) - MOUNT_HEIGHT_M
    path = np.column_stack([x, y])
    tangent = np.gradient(path, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    return path + LANE_M * left, tangent, z


def build_corridor(route: RecordedRoute, seed: int) -> World:
    """The world along the route (see the module docstring)."""
    rng = np.random.default_rng([seed, 271])
    centre, tangent, z = _road_samples(route)
    terrain = PathTerrain(centre, z)
    road = cKDTree(centre)
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    mesh = MeshBuilder()
    bounds = (*(centre.min(axis=0) - CORRIDOR_M), *(centre.max(axis=0) + CORRIDOR_M))
    _ground(mesh, terrain, road, bounds)
    _markings(mesh, terrain, centre, tangent, left)
    taken = _Occupancy()
    last_placed: dict[str, float] = {}
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    for k in range(len(centre)):
        for side in (-1.0, 1.0):
            _place_along(
                mesh, rng, terrain, road, taken, centre[k], tangent[k], side * left[k], travelled[k], last_placed, side
            )
    return mesh.build(terrain, bounds)


class _Occupancy:
    """Discs already taken by objects, hashed on a grid so that each check looks at nearby cells only."""

    CELL_M = 40.0  # more than the sum of two building radii

    def __init__(self) -> None:
        self.cells: dict[tuple[int, int], list[tuple[float, float, float]]] = {}

    def _cell(self, xy) -> tuple[int, int]:
        return int(np.floor(xy[0] / self.CELL_M)), int(np.floor(xy[1] / self.CELL_M))

    def free(self, xy: np.ndarray, radius: float) -> bool:
        cx, cy = self._cell(xy)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for x, y, r in self.cells.get((cx + dx, cy + dy), ()):
                    if np.hypot(xy[0] - x, xy[1] - y) < r + radius:
                        return False
        return True

    def take(self, xy: np.ndarray, radius: float) -> None:
        self.cells.setdefault(self._cell(xy), []).append((float(xy[0]), float(xy[1]), float(radius)))


def _clear_of_road(road: cKDTree, points: np.ndarray, clearance: float) -> bool:
    dist, _ = road.query(np.atleast_2d(points))
    return bool(np.all(dist > clearance))


def _place_along(mesh, rng, terrain, road, taken: _Occupancy, centre, tangent, outward, s, last, side) -> None:
    """Try each kind of roadside object at this path sample on one side, each at its own spacing."""
    key = "L" if side > 0 else "R"
    curb = ROAD_HALF_M
    yaw = float(np.arctan2(tangent[1], tangent[0]))

    def due(kind: str, spacing: float) -> bool:
        return s - last.get(kind + key, -1e9) >= spacing

    if due("building", rng.uniform(14.0, 30.0)):
        width, depth = rng.uniform(10.0, 26.0), rng.uniform(10.0, 18.0)
        setback = rng.uniform(0.5, 4.0)
        mid = centre + (curb + SIDEWALK_M + setback + depth / 2) * outward
        radius = 0.5 * np.hypot(width, depth)
        corners = mid + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) @ np.diag([width / 2, depth / 2]) @ np.array(
            [tangent, outward]
        )
        if taken.free(mid, radius) and _clear_of_road(road, np.vstack([corners, mid]), curb + SIDEWALK_M):
            local = MeshBuilder()
            heights = terrain.height(corners[:, 0], corners[:, 1])
            rect = np.array([-width / 2, -depth / 2, width / 2, depth / 2])
            building(local, rect, heights, rng, int(rng.integers(2, 7)), TOWN.floor_height_m)
            mesh.add_placed(local, float(np.arctan2(outward[1], outward[0])) - np.pi / 2, mid)
            taken.take(mid, radius)
            last["building" + key] = s
    if due("tree", rng.uniform(8.0, 14.0)):
        xy = centre + (curb + 0.9) * outward
        if taken.free(xy, 1.0) and _clear_of_road(road, xy, curb + 0.5):
            trees(mesh, xy[None], terrain.height(xy[None, 0], xy[None, 1]) + 0.15, rng, 1.0)
            taken.take(xy, 1.5)
            last["tree" + key] = s
    if due("lamp", 30.0):
        xy = centre + (curb + 0.4) * outward
        if taken.free(xy, 0.5) and _clear_of_road(road, xy, curb):
            street_lights(mesh, xy[None], terrain.height(xy[None, 0], xy[None, 1]) + 0.15, -outward[None])
            taken.take(xy, 0.5)
            last["lamp" + key] = s
    if due("sign", rng.uniform(60.0, 140.0)):
        xy = centre + (curb + 0.5) * outward
        if taken.free(xy, 0.5) and _clear_of_road(road, xy, curb):
            signs(mesh, xy[None], terrain.height(xy[None, 0], xy[None, 1]) + 0.15, -side * tangent[None], rng)
            taken.take(xy, 0.5)
            last["sign" + key] = s
    if due("car", rng.uniform(6.0, 16.0)):
        xy = centre + (curb - 1.1) * outward
        # Parked cars sit in the parking lane: clear of every driving line (1.75 m right of centre).
        if rng.random() < 0.5 and taken.free(xy, 2.5) and _clear_of_road(road, xy, curb - 2.0):
            cars(mesh, xy[None], terrain.height(xy[None, 0], xy[None, 1]), np.array([yaw]), rng)
            taken.take(xy, 2.5)
        last["car" + key] = s


def _ground(mesh: MeshBuilder, terrain: PathTerrain, road: cKDTree, bounds, step: float = 2.0) -> None:
    """Ground cells within the corridor: asphalt on the road, concrete sidewalk (a curb higher), grass beyond."""
    x0, y0, x1, y1 = bounds
    gx, gy = np.meshgrid(np.arange(x0, x1 + step, step), np.arange(y0, y1 + step, step), indexing="ij")
    dist, _ = road.query(np.column_stack([gx.ravel(), gy.ravel()]))
    dist = dist.reshape(gx.shape)
    gz = terrain.height(gx, gy) + np.where(dist > ROAD_HALF_M, 0.15, 0.0)
    verts = np.stack([gx, gy, gz], axis=-1)
    corners = np.stack([verts[:-1, :-1], verts[1:, :-1], verts[1:, 1:], verts[:-1, 1:]], axis=2).reshape(-1, 4, 3)
    cell_dist = (dist[:-1, :-1] + dist[1:, :-1] + dist[1:, 1:] + dist[:-1, 1:]).ravel() / 4
    inside = cell_dist < CORRIDOR_M
    material = np.where(
        cell_dist < ROAD_HALF_M,
        Material.ASPHALT,
        np.where(cell_dist < ROAD_HALF_M + SIDEWALK_M, Material.CONCRETE, Material.GRASS),
    )
    mesh.add(quads(corners[inside]), np.repeat(material[inside], 2).astype(np.uint8))


def _markings(mesh: MeshBuilder, terrain: PathTerrain, centre, tangent, left) -> None:
    """Dashed centre line (3 m of every 9 m) and solid lines between driving and parking lanes."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    dash = (s % 9.0) < 3.0
    pieces = []
    for offset, keep in ((0.0, dash), (3.5, np.ones_like(dash)), (-3.5, np.ones_like(dash))):
        a = centre[:-1] + offset * left[:-1]
        b = centre[1:] + offset * left[1:]
        use = keep[:-1] & keep[1:] & (np.linalg.norm(b - a, axis=1) < 4.0)
        w = 0.06 * left[:-1]
        quad = np.stack([a - w, b - w, b + w, a + w], axis=1)[use]
        pieces.append(quad)
    quad = np.concatenate(pieces)
    z = terrain.height(quad[..., 0], quad[..., 1]) + PAINT_LIFT_M
    mesh.add(quads(np.concatenate([quad, z[..., None]], axis=-1)), Material.PAINT)


def plan_trajectory(opts: SimOptions) -> Plan:
    from odometry.sim.agents import AgentBoxes

    stamps, poses = load_poses(opts.poses, opts.format, opts.frame)
    if opts.frames is not None:
        # Build the world only along the part of the trajectory that will be rendered.
        keep = stamps <= (opts.frames + 2) / 10.0 + 1.0
        keep[: max(2, int(keep.sum()))] = True
        stamps, poses = stamps[keep], poses[keep]
    route = RecordedRoute(stamps, poses)
    path = Path(opts.poses).resolve()
    key = ("trajectory", str(path), path.stat().st_mtime_ns, opts.frame, opts.format, opts.seed)
    agents = AgentBoxes.empty()
    return Plan(
        f"sim-trajectory-{path.stem}-{opts.seed}",
        route,
        key,
        partial(build_corridor, route, opts.seed),
        agents,
        opts.seed,
    )
