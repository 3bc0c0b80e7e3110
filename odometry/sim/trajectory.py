"""``sim:trajectory?poses=FILE``: streets generated along a recorded trajectory.

The file is a KITTI pose file (12 values per line, 10 Hz) or a TUM trajectory (``stamp tx ty tz qx qy qz
qw``). KITTI ground truth holds the poses of camera 0 (x right, y down, z forward); the simulated LiDAR sits
where KITTI's does on that rig: ``mount=kitti`` (the default for camera-frame files) places it with KITTI's
velodyne -> cam0 transform ``Tr`` (`KITTI_TR`, sequence 00's: the velodyne looks 0.4 deg higher than the
camera, is rolled 0.46 deg against it and sits 0.29 m behind it), ``mount=FILE`` with the ``Tr`` of a KITTI
``calib.txt``, and the LiDAR poses are ``inv(Tr) @ P @ Tr`` (x forward, y left, z up; the first the identity),
as KITTI's development kit defines them; ``mount=none`` uses the camera's own poses turned into vehicle axes
(``C @ P @ inv(C)``, ``C`` the cam -> vehicle rotation). TUM files are taken as z-up LiDAR poses already
(``frame=cam`` or ``frame=zup`` overrides the guess; ``mount`` applies to camera-frame poses only).

Ground truth: the file's horizontal path and orientations, with each height replaced by the road surface
under it plus `MOUNT_HEIGHT_M` (`odometry.sim.ground` says how that surface is fitted to the file's heights
and orientations, and why). One fit per file, so a frame's ground truth does not depend on the window.

The window: ``start=K`` skips the first K poses (frame 0 is then a sweep that ends at pose K+1) and
``frames=N`` renders N frames. The world is built along the window and `LEAD_M` of road before and after
it (the file's own path where it has one, a straight road beyond its ends): a recording starts in motion,
in the middle of a street. The streets (`odometry.sim.street`, `odometry.sim.lots`): a road with lane
markings under the path (the path keeps to the right lane), side streets branching off it, and along every
road a parking lane, a sidewalk and lots, with the irregular spacing of real streets. With ``agents=1`` (the
default) cars come the other way and people walk the sidewalks (`route_agents`).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from odometry.base.errors import ConfigError, DataError, FileFormatError
from odometry.base.pose_files import read_trajectory
from odometry.base.sensors import get_sensor
from odometry.datasets.kitti import cam0_to_lidar_poses, read_calib_tr
from odometry.sim.agents import AgentBoxes
from odometry.sim.export import KITTI_TR
from odometry.sim.ground import GridTerrain, RoadFit, fit_road, path_samples
from odometry.sim.layout import TOWN
from odometry.sim.lots import lay_out, side_streets
from odometry.sim.materials import Material
from odometry.sim.routes import RecordedRoute
from odometry.sim.scenarios import Plan, SimOptions
from odometry.sim.street import OPEN_ROAD_SPEED_MPS, Polyline, mark_revisits
from odometry.sim.world import CURB_HEIGHT_M, PAINT_LIFT_M, MeshBuilder, World, quads

#: cam0 axes -> vehicle axes: x_vehicle = z_cam, y_vehicle = -x_cam, z_vehicle = -y_cam.
CAM_TO_VEHICLE = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

ROAD_HALF_M = TOWN.road_half_width_m
SIDEWALK_M = TOWN.sidewalk_m
LANE_M = TOWN.lane_offset_m
#: Ground is built this far from every road.
CORRIDOR_M = 90.0
#: Road built before and after the rendered window.
LEAD_M = 120.0
#: Version of the street worlds (`Plan.world_version`): 2 has turbid foliage, gardens and fewer parked cars;
#: 3 has moving traffic (`route_agents`); 4 keeps the returns KITTI's recordings keep (up to 80 m, not the
#: data sheet's 120 m); 5 gives the HDL-64E the per-beam calibration errors measured on KITTI's scans (both in
#: `RECORDED_UNITS`) and mounts it as KITTI's velodyne (``mount=kitti``), not as its camera.
STREETS_VERSION = "streets5"
#: Traffic along a recorded route (``agents=1``): cars in the oncoming lane per kilometre of road (KITTI's
#: residential drives meet one every few hundred metres) and people per kilometre of sidewalk.
ONCOMING_CARS_PER_KM = 5.0
PEDESTRIANS_PER_KM = 10.0


def load_poses(
    path: str, fmt: str = "auto", frame: str = "auto", mount: str = "kitti"
) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, z-up LiDAR poses) from a KITTI or TUM file (``mount``: see the module docstring); `DataError`
    for a missing or malformed file (the reader checks that stamps increase and rotations are rotations)."""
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
        if mount == "none":
            poses = CAM_TO_VEHICLE @ poses @ np.linalg.inv(CAM_TO_VEHICLE)
        else:
            calib = mount_file(mount)
            poses = cam0_to_lidar_poses(poses, KITTI_TR if calib is None else read_calib_tr(calib))
    return stamps - stamps[0], poses


def mount_file(mount: str) -> Path | None:
    """The calibration file a ``mount`` option names; None for the built-in ``kitti`` and ``none``."""
    return None if mount in {"kitti", "none"} else Path(mount)


def _extend(s: np.ndarray, xy: np.ndarray, start: float, end: float, spacing: float = 1.0):
    """Arc lengths from ``start`` to ``end`` and the path ``xy`` (given at arc lengths ``s``) there, going
    straight on beyond its ends."""
    grid = np.arange(start, end + 1e-9, spacing)
    out = np.column_stack([np.interp(grid, s, xy[:, k]) for k in range(2)])
    for beyond, anchor, other in ((grid < s[0], 0, min(5, len(s) - 1)), (grid > s[-1], -1, max(-6, -len(s)))):
        if beyond.any():
            direction = xy[anchor] - xy[other]
            direction /= max(float(np.linalg.norm(direction)), 1e-9)
            out[beyond] = xy[anchor] + np.abs(grid[beyond] - s[anchor])[:, None] * direction
    return grid, out


def _fit(stamps: np.ndarray, poses: np.ndarray) -> RoadFit:
    """The road surface of the whole file (ground truth must not depend on the window)."""
    s, samples = path_samples(stamps, poses)
    if s[-1] < 2.0:
        raise DataError(f"trajectory covers only {s[-1]:.1f} m; the simulator needs a drive")
    _, ends = _extend(s, samples[:, :2, 3], -LEAD_M, s[-1] + LEAD_M, spacing=4.0)
    # Beyond the corridor the surface keeps the height of its edge (the far ends of side streets).
    return fit_road(stamps, poses, CORRIDOR_M + 10.0, extra_xy=ends)


def _main_street(stamps: np.ndarray, poses: np.ndarray, window: tuple[float, float]) -> Polyline:
    """Road centre line (the path's right lane is the path) over the window and `LEAD_M` either side."""
    s, samples = path_samples(stamps, poses, spacing=1.0)
    times = np.interp(s, *_arc_time(stamps, poses))
    first, last = np.interp(window, times, s)
    grid, xy = _extend(s, samples[:, :2, 3], first - LEAD_M, last + LEAD_M)
    tangent = np.gradient(xy, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    speed = np.gradient(s) / np.maximum(np.gradient(times), 1e-3)
    return Polyline(xy + LANE_M * np.column_stack([-tangent[:, 1], tangent[:, 0]]), np.interp(grid, s, speed))


def _arc_time(stamps: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length, stamp) pairs of the moving poses, increasing."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1))])
    moving = np.concatenate([[True], np.diff(s) > 1e-6])
    return s[moving], stamps[moving]


def build_streets(terrain: GridTerrain, main: Polyline, seed: int) -> World:
    """The world along ``main`` (see the module docstring)."""
    rng = np.random.default_rng([seed, 271])
    mark_revisits([main])  # no side street branches off a stretch driven before
    streets = [main, *side_streets([main], rng)]
    mark_revisits(streets)
    road = cKDTree(np.vstack([street.resampled(1.0) for street in streets]))
    everything = np.vstack([street.xy for street in streets])
    bounds = (*(everything.min(axis=0) - CORRIDOR_M), *(everything.max(axis=0) + CORRIDOR_M))
    mesh = MeshBuilder()
    _ground(mesh, terrain, road, bounds)
    _sidewalks(mesh, terrain, streets, road)
    _markings(mesh, terrain, main.xy, main.tangent, np.column_stack([-main.tangent[:, 1], main.tangent[:, 0]]))
    lay_out(mesh, terrain, streets, bounds, rng)
    return mesh.build(terrain, bounds)


def _ground(mesh: MeshBuilder, terrain, road: cKDTree, bounds, step: float = 2.0) -> None:
    """Ground cells within the corridor: asphalt at road level near every road, grass a curb higher beyond.

    The grid does not draw the curb: on a 2 m grid it would zig-zag along every road that is not parallel
    to the grid's axes, giving the scans steps along the road that real curbs do not have. The cells where
    the grid rises to the lawn's height lie under the sidewalk ribbons of `_sidewalks`.
    """
    x0, y0, x1, y1 = bounds
    gx, gy = np.meshgrid(np.arange(x0, x1 + step, step), np.arange(y0, y1 + step, step), indexing="ij")
    dist, _ = road.query(np.column_stack([gx.ravel(), gy.ravel()]))
    dist = dist.reshape(gx.shape)
    low = dist < ROAD_HALF_M + np.sqrt(2.0) * step  # every cell holding a road point stays at road level
    gz = terrain.height(gx, gy) + np.where(low, 0.0, CURB_HEIGHT_M)
    verts = np.stack([gx, gy, gz], axis=-1)
    corners = np.stack([verts[:-1, :-1], verts[1:, :-1], verts[1:, 1:], verts[:-1, 1:]], axis=2).reshape(-1, 4, 3)
    cell_dist = (dist[:-1, :-1] + dist[1:, :-1] + dist[1:, 1:] + dist[:-1, 1:]).ravel() / 4
    inside = cell_dist < CORRIDOR_M
    material = np.where(cell_dist < ROAD_HALF_M + np.sqrt(2.0) * step, Material.ASPHALT, Material.GRASS)
    mesh.add(quads(corners[inside]), np.repeat(material[inside], 2).astype(np.uint8))


def _sidewalks(mesh: MeshBuilder, terrain, streets: list[Polyline], road: cKDTree, step: float = 2.0) -> None:
    """Along both sides of every street: the curb face, the sidewalk and a lawn strip, a curb above the road
    and following the street exactly; cut where another road crosses them (junctions, side streets)."""
    offsets = (ROAD_HALF_M, ROAD_HALF_M + SIDEWALK_M, ROAD_HALF_M + SIDEWALK_M + 3.0)
    for street in streets:
        s = np.append(np.arange(0.0, street.length, step), street.length)
        for side in (1.0, -1.0):
            edges = [street.at(s, side * offset)[0] for offset in offsets]
            for near, far, material in ((edges[0], edges[1], Material.CONCRETE), (edges[1], edges[2], Material.GRASS)):
                xy = np.stack([near[:-1], near[1:], far[1:], far[:-1]], axis=1)
                distance, _ = road.query(xy.reshape(-1, 2))
                keep = np.all(distance.reshape(-1, 4) > ROAD_HALF_M - 0.05, axis=1)
                z = terrain.height(xy[..., 0], xy[..., 1]) + CURB_HEIGHT_M + 0.005
                mesh.add(quads(np.concatenate([xy, z[..., None]], axis=-1)[keep]), material)
            kerb = edges[0]
            distance, _ = road.query(kerb)
            keep = (distance[:-1] > ROAD_HALF_M - 0.05) & (distance[1:] > ROAD_HALF_M - 0.05)
            z = terrain.height(kerb[:, 0], kerb[:, 1])
            bottom, top = np.column_stack([kerb, z]), np.column_stack([kerb, z + CURB_HEIGHT_M + 0.005])
            face = np.stack([bottom[:-1], bottom[1:], top[1:], top[:-1]], axis=1)[keep]
            mesh.add(quads(face), Material.CONCRETE)


def _markings(mesh: MeshBuilder, terrain, centre, tangent, left) -> None:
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


def route_agents(main: Polyline, terrain, rng: np.random.Generator) -> AgentBoxes:
    """Cars in the oncoming lane of the route's road, each driving all of it at its own steady speed, and
    people walking up and down stretches of its sidewalks (not along open roads).

    No car drives in the route's own lane: one at a steady speed would run into the recorded vehicle where
    it stops. A car starts over at the far end of the road, `LEAD_M` beyond the rendered window.
    """
    km = main.length / 1000.0
    cars = int(rng.poisson(ONCOMING_CARS_PER_KM * km))
    lane = main.at(np.arange(0.0, main.length, 2.0), LANE_M)[0][::-1]
    cruise = float(np.median(main.speed[main.speed > 1.0])) if bool((main.speed > 1.0).any()) else 10.0
    paths = [lane] * cars
    speeds = list(cruise * rng.uniform(0.75, 1.1, cars))
    sizes = [[rng.uniform(4.0, 4.8), 1.8, rng.uniform(1.4, 1.6)] for _ in range(cars)]
    phases = list(rng.uniform(0.0, main.length, cars))
    walkers = 0
    for _ in range(int(rng.poisson(PEDESTRIANS_PER_KM * km))):
        s0 = rng.uniform(0.0, max(main.length - 60.0, 1.0))
        if main.speed_at(s0) > OPEN_ROAD_SPEED_MPS:
            continue
        walk = rng.uniform(20.0, 60.0)
        offset = rng.choice([-1.0, 1.0]) * (ROAD_HALF_M + rng.uniform(0.6, SIDEWALK_M - 0.4))
        paths.append(main.at(np.linspace(s0, s0 + walk, 16), offset)[0])
        speeds.append(rng.uniform(0.9, 1.6))
        sizes.append([0.5, 0.6, rng.uniform(1.55, 1.9)])
        phases.append(rng.uniform(0.0, 2.0 * walk))
        walkers += 1
    return AgentBoxes(
        paths=paths,
        lift=np.array([0.0] * cars + [CURB_HEIGHT_M] * walkers),
        speed=np.array(speeds),
        phase=np.array(phases),
        size=np.array(sizes).reshape(-1, 3),
        material=np.array([Material.CAR_PAINT] * cars + [Material.CLOTH] * walkers, dtype=np.int64),
        wrap=np.array([True] * cars + [False] * walkers),
        terrain=terrain,
    )


def plan_trajectory(opts: SimOptions) -> Plan:
    stamps, poses = load_poses(opts.poses, opts.format, opts.frame, opts.mount)
    if not 0 <= opts.start < len(poses) - 1:
        raise ConfigError(f"start={opts.start}: the trajectory has {len(poses)} poses")
    fit = _fit(stamps, poses)
    offset = stamps[opts.start]
    route = RecordedRoute(stamps[opts.start :] - offset, fit.poses[opts.start :])
    sweep = 1.0 / get_sensor(opts.sensor).rate_hz
    end = route.duration if opts.frames is None else min(route.duration, (opts.frames + 1) * sweep)
    main = _main_street(stamps, fit.poses, (offset, offset + end))
    path = Path(opts.poses).resolve()
    files = [path] + [f.resolve() for f in [mount_file(opts.mount)] if f is not None and f.is_file()]
    file_key = tuple((str(f), f.stat().st_mtime_ns) for f in files)
    key = ("trajectory", file_key, opts.frame, opts.format, opts.mount, opts.seed, opts.start, end)
    return Plan(
        f"sim-trajectory-{path.stem}-{opts.seed}",
        route,
        key,
        partial(build_streets, fit.terrain, main, opts.seed),
        route_agents(main, fit.terrain, np.random.default_rng([opts.seed, 272])) if opts.agents else AgentBoxes.empty(),
        opts.seed,
        world_version=STREETS_VERSION,
    )
