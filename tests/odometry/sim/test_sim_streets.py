"""Streets along a recorded path: objects keep off the road, a street driven twice is built once, facades
have depth, and a scan is held along the street about as firmly as a real KITTI scan is (and no more)."""

import os
from pathlib import Path

import numpy as np
import pytest
from kiss_icp.config import load_config
from kiss_icp.kiss_icp import KissICP
from scipy.spatial import cKDTree

from odometry.base.pose_files import write_tum_poses
from odometry.base.sensors import get_sensor
from odometry.datasets import open_sequence
from odometry.sim.buildings import building
from odometry.sim.materials import Material
from odometry.sim.raycast import WorldScene
from odometry.sim.sensors import beam_elevations_deg
from odometry.sim.sequence import scene_for
from odometry.sim.world import MeshBuilder

GROUND = [Material.ASPHALT, Material.PAINT, Material.CONCRETE, Material.GRASS]


def _write_drive(path: Path, xy: np.ndarray, rate_hz: float = 10.0) -> Path:
    """A level TUM trajectory through ``xy`` (one pose per sample), heading along the path."""
    heading = np.gradient(xy, axis=0)
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    poses = np.repeat(np.eye(4)[None], len(xy), axis=0)
    c, s = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = 1.73
    write_tum_poses(path, np.arange(len(xy)) / rate_hz, poses)
    return path


def _s_curve(count: int, step: float) -> np.ndarray:
    s = np.arange(count) * step
    return np.column_stack([s, 25.0 * np.sin(s / 60.0)])


def _registration_information(points: np.ndarray, voxel: float = 1.8) -> tuple[float, float]:
    """Point-to-plane information of a scan along its x and y axes: sum of n_x^2 and n_y^2 over one
    keypoint per ``voxel`` (as KISS-ICP samples its source), normals from the 12 nearest points."""
    points = points[(np.linalg.norm(points, axis=1) > 2.5) & (np.linalg.norm(points, axis=1) < 100.0)]
    _, first = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    keypoints = points[np.sort(first)]
    _, neighbours = cKDTree(points).query(keypoints, k=12)
    centred = points[neighbours] - points[neighbours].mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    normal = vectors[:, :, 0]
    planar = values[:, 1] > 4 * values[:, 0]
    return float(np.sum(normal[planar, 0] ** 2)), float(np.sum(normal[planar, 1] ** 2))


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    path = _write_drive(tmp_path_factory.mktemp("street") / "s.tum", _s_curve(400, 1.0))
    return open_sequence(f"sim:trajectory?poses={path}&sensor=hdl64&deskewed=1")


def test_objects_keep_off_the_driving_lanes(street):
    world = scene_for(street.plan).world
    centre = street.gt_poses[:, :2, 3] + 1.75 * street.gt_poses[:, :2, 1]  # the path keeps to the right lane
    vertices = world.triangles.reshape(-1, 3).astype(np.float64)
    ground = world.terrain.height(vertices[:, 0], vertices[:, 1])
    # Anything at the height of a car body, that is not the road surface itself.
    solid = ~np.isin(np.repeat(world.materials, 3), GROUND) & (vertices[:, 2] - ground < 1.9)
    distance, _ = cKDTree(centre).query(vertices[solid, :2])
    span = np.linalg.norm(vertices[solid, :2] - street.gt_poses[0, :2, 3], axis=1) > 30.0  # beyond the lead-in
    assert distance[span].min() > 3.4  # two 3.5 m lanes, less a few centimetres of a mirror


def test_a_street_driven_twice_is_built_once(tmp_path):
    there = _s_curve(300, 1.0)
    tangent = np.gradient(there[::-1], axis=0)
    back = there[::-1] + 3.5 * np.column_stack([tangent[:, 1], -tangent[:, 0]])  # the other lane
    one_way = open_sequence(f"sim:trajectory?poses={_write_drive(tmp_path / 'a.tum', there)}&sensor=vlp16")
    drive = _write_drive(tmp_path / "b.tum", np.vstack([there, back]))
    both = open_sequence(f"sim:trajectory?poses={drive}&sensor=vlp16")
    assert len(scene_for(both.plan).world) < 1.25 * len(scene_for(one_way.plan).world)


def test_relief_facades_have_depth_and_plain_ones_do_not():
    rng = np.random.default_rng(3)
    depths = {}
    for relief in (False, True):
        mesh = MeshBuilder()
        building(mesh, np.array([0.0, 0.0, 30.0, 12.0]), np.zeros(4), rng, 4, 3.2, relief=relief)
        scene = WorldScene(mesh.build(None, (0.0, 0.0, 30.0, 12.0)))
        along = np.linspace(2.0, 28.0, 400)
        z = 0.15 + 0.9 + 0.5 + 3.2 * np.arange(3)  # half a metre above each storey's sills
        origins = np.column_stack([np.repeat(along, 3), np.full(1200, -5.0), np.tile(z, 400)])
        distance, _ = scene.cast(origins, np.tile([0.0, 1.0, 0.0], (1200, 1)))
        depths[relief] = distance[np.isfinite(distance)]
    assert np.ptp(depths[False]) < 0.05  # glass just in front of a flat wall
    assert np.ptp(depths[True]) > 0.14  # window reveals between piers


def test_a_scan_is_held_along_the_street_as_real_scans_are(street):
    along, across = zip(*(_registration_information(street[k].points) for k in (30, 120, 250)), strict=True)
    # Real KITTI HDL-64E scans (00 and 05, frames 0-9) give 200-320 along the street by this measure and
    # 250-340 across it; the corridor of facades this simulator built before gave 50-115 along.
    assert 150 < np.mean(along) < 450
    assert 0.6 < np.mean(along) / np.mean(across) < 1.6


@pytest.fixture(scope="module")
def kitti_scans():
    """Real KITTI scans: 00 and 05, frames 0 and 9."""
    root = os.environ.get("LOOPCLOSURE_TEST_DATA")
    if not root:
        pytest.skip("needs LOOPCLOSURE_TEST_DATA (real KITTI)")
    real = []
    for name in ("00", "05"):
        seq = open_sequence(f"kitti:{Path(root) / 'kitti' / 'sequences' / name}")
        real += [seq[k].points.astype(np.float64) for k in (0, 9)]
    return real


@pytest.fixture(scope="module")
def street_00(kitti_scans):
    """The simulated street of KITTI route 00, first 60 frames (rendered when asked for)."""
    poses = Path(os.environ["LOOPCLOSURE_TEST_DATA"]) / "kitti_gt_poses" / "00.txt"
    return open_sequence(f"sim:trajectory?poses={poses}&sensor=hdl64&frames=60&deskewed=1")


@pytest.fixture(scope="module")
def kitti_and_street_scans(kitti_scans, street_00):
    """The real scans and frames 0, 30 and 59 of the simulated street."""
    return kitti_scans, [street_00[k].points for k in (0, 30, 59)]


def test_along_street_information_matches_real_kitti(kitti_and_street_scans):
    real, simulated = ([_registration_information(p)[0] for p in scans] for scans in kitti_and_street_scans)
    assert 0.6 < np.mean(simulated) / np.mean(real) < 1.6


def test_street_scans_keep_only_the_returns_kittis_recordings_keep(street, tmp_path):
    # A deskewed scan is expressed at the sweep's end, up to one sweep's travel (~1 m) from where it was taken.
    assert max(np.linalg.norm(street[k].points, axis=1).max() for k in (30, 120)) < 80.0 + 1.5
    other = open_sequence(f"sim:trajectory?poses={_write_drive(tmp_path / 'v.tum', _s_curve(50, 1.0))}&sensor=vlp16")
    assert other.sim_sensor.max_return_m == other.sim_sensor.profile.max_range  # only KITTI's unit is cut


def test_far_returns_are_about_as_rare_as_in_real_kitti(kitti_and_street_scans):
    real, simulated = ([np.mean(np.linalg.norm(p, axis=1) > 60.0) for p in scans] for scans in kitti_and_street_scans)
    # Real: 0.6-0.9 % of the points beyond 60 m; with the data sheet's 120 m the streets had 1.7-2.5 %.
    assert 0.5 < np.mean(simulated) / np.mean(real) < 1.8


def test_kiss_icp_picks_up_the_motion_of_a_street_entered_at_speed(street):
    # The route starts at 10 m/s, as a recording does; KISS-ICP starts from rest. The corridor of flat
    # facades this simulator built before held it still: 62 m behind after these 60 frames.
    config = load_config(None)
    config.data.max_range = street.sensor.max_range
    config.mapping.voxel_size = street.sensor.max_range / 100.0
    odometry = KissICP(config)
    estimates = []
    for index in range(60):
        odometry.register_frame(street[index].points, np.array([]))
        estimates.append(odometry.last_pose.copy())
    gt = np.linalg.inv(street.gt_poses[0]) @ street.gt_poses[:60]
    est = np.asarray(estimates)
    travelled = np.linalg.norm(np.diff(est[:, :2, 3], axis=0), axis=1).cumsum()
    assert gt[-1, 0, 3] > 50.0
    assert travelled[9] > 0.8 * np.linalg.norm(np.diff(gt[:11, :2, 3], axis=0), axis=1).sum()  # it moves
    assert np.linalg.norm(est[-1, :2, 3] - gt[-1, :2, 3]) < 1.0  # the target after 80 frames


#: Above-ground points per class in SemanticKITTI (its label content over KITTI 00-10, renormalised to
#: what stands above the road: vegetation + trunk 27.3 %, building 13.3 %, car 4.3 %, fence, pole, sign 7.6 %).
SEMANTIC_KITTI_ABOVE_GROUND = {"vegetation": 0.52, "building": 0.25, "car": 0.08}
CLASSES = {
    "vegetation": [Material.CANOPY, Material.FOLIAGE, Material.BARK],
    "building": [Material.CONCRETE, Material.BRICK, Material.GLASS],
    "car": [Material.CAR_PAINT, Material.TIRE],
}


def test_streets_are_green_like_real_ones(street):
    # What the streets are built of: without the moving traffic, a car passing at one of four frames would
    # swing the shares by 15 points.
    static = open_sequence(street.uri + "&agents=0")
    counts = dict.fromkeys(CLASSES, 0)
    for index in (40, 130, 220, 310):
        sweep = static.render(index)
        above = sweep.materials[sweep.points[:, 2] > 0.3 - 1.73]  # higher than a curb above the road
        for name, materials in CLASSES.items():
            counts[name] += int(np.isin(above, materials).sum())
    share = {name: count / sum(counts.values()) for name, count in counts.items()}
    # Before foliage was modelled as the streets' main cover: vegetation 7-13 %, cars 40-44 % (routes 00, 05, 07).
    assert share["vegetation"] > 0.5 * SEMANTIC_KITTI_ABOVE_GROUND["vegetation"]
    assert share["car"] < 4 * SEMANTIC_KITTI_ABOVE_GROUND["car"]
    assert share["building"] < 2.5 * SEMANTIC_KITTI_ABOVE_GROUND["building"]


def test_traffic_comes_the_other_way_and_people_keep_to_the_sidewalks(street):
    """``agents=1`` (the default): cars drive the oncoming lane against the route, people walk the sidewalks,
    nothing moves in the route's own lane, and the scans see the cars pass; ``agents=0``: nothing moves."""
    agents = street.plan.agents
    cars = agents.material == Material.CAR_PAINT
    assert cars.any() and (~cars).any()
    path, heading = street.gt_poses[:, :2, 3], street.gt_poses[:, :2, 0]
    tree = cKDTree(path)
    times = np.linspace(0.0, street.stamps[-1], 200)
    for k in range(len(agents)):
        position, direction = agents.state(times, k)
        _, nearest = tree.query(position[:, :2])
        beside = (nearest > 0) & (nearest < len(path) - 1)  # beside the recorded path, not beyond its ends
        if not beside.any():
            continue
        left = np.column_stack([-heading[nearest, 1], heading[nearest, 0]])
        from_centre = ((position[:, :2] - path[nearest]) * left).sum(1)[beside] - 1.75
        if cars[k]:
            assert np.abs(from_centre - 1.75).max() < 0.3  # the middle of the oncoming lane
            assert ((direction[:, :2] * heading[nearest]).sum(1)[beside] < -0.9).all()
        else:
            assert np.abs(from_centre).min() > 5.7  # behind the curb
    assert len(open_sequence(street.uri + "&agents=0").plan.agents) == 0
    # The frame where a car passes closest: its returns are there with traffic and not without.
    car_ids = np.flatnonzero(cars)
    gaps = np.array([np.linalg.norm(agents.state(street.stamps, k)[0][:, :2] - path, axis=1) for k in car_ids])
    car, frame = np.unravel_index(np.argmin(gaps), gaps.shape)
    assert gaps[car, frame] < 15.0
    where = agents.state(street.stamps[frame : frame + 1], car_ids[car])[0][0]
    counts = []
    for sequence in (street, open_sequence(street.uri + "&agents=0")):
        scan = sequence[frame]
        world = scan.points @ sequence.gt_poses[frame][:3, :3].T + sequence.gt_poses[frame][:3, 3]
        body = (world[:, 2] > where[2] + 0.4) & (world[:, 2] < where[2] + 1.3)  # above the road, below the roof
        counts.append(int((body & (np.linalg.norm(world[:, :2] - where[:2], axis=1) < 1.5)).sum()))
    assert counts[0] > 30 and counts[1] < 5


def _ring_height_steps(points: np.ndarray) -> float:
    """How much each HDL-64E ring's road height jumps from one ring to the next (metres, per ring).

    A plane is fitted to the road 4-30 m ahead of and behind the car; each road point 6-40 m from it goes to
    the beam whose nominal elevation is nearest; the median height residual of each ring that has enough
    road under it is that ring's offset, and the spread of successive differences / sqrt(2) what one ring
    adds on its own (the slow variation across the rings, from the road's shape, cancels out).
    """
    nominal = beam_elevations_deg(get_sensor("hdl64"))
    road = (np.abs(points[:, 1]) < 4) & (np.abs(points[:, 0]) > 4) & (np.abs(points[:, 0]) < 30) & (points[:, 2] < -1)
    design = np.column_stack([np.ones(road.sum()), points[road, :2]])
    inliers = np.ones(road.sum(), bool)
    for _ in range(10):
        plane, *_ = np.linalg.lstsq(design[inliers], points[road, 2][inliers], rcond=None)
        inliers = np.abs(points[road, 2] - design @ plane) < 0.08
    r = np.linalg.norm(points[:, :2], axis=1)
    residual = points[:, 2] - (plane[0] + points[:, :2] @ plane[1:])
    near = (np.abs(points[:, 1]) < 6) & (r > 6) & (r < 40) & (np.abs(residual) < 0.15) & (points[:, 2] < -1)
    elevation = np.degrees(np.arctan2(points[near, 2], r[near]))
    ring = np.abs(elevation[:, None] - nominal[None]).argmin(axis=1)
    on_beam = np.abs(elevation - nominal[ring]) < 0.12
    members = [on_beam & (ring == b) for b in range(len(nominal))]
    offsets = [np.median(residual[near][m]) for m in members if m.sum() >= 50]
    return float(np.std(np.diff(offsets)) / np.sqrt(2))


def test_per_beam_calibration_errors_are_as_large_as_kittis_unit(kitti_scans, street_00):
    real = np.median([_ring_height_steps(p) for p in kitti_scans])
    simulated = np.median([_ring_height_steps(street_00[k].points) for k in range(0, 60, 6)])
    # Real KITTI: 1.5-1.7 cm; with the simulator's default unit (0.04 deg, 1 cm per beam) the street gave
    # 0.57 of that, with KITTI's (`RECORDED_UNITS`) 1.09.
    assert 0.8 < simulated / real < 1.3
