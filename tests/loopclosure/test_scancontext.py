import numpy as np
import pytest

from loopclosure.descriptor import load_descriptor
from loopclosure.scancontext import ScanContextConfig, ring_key, scan_context, scan_context_distance
from odometry.base.errors import EmptyScanError, NonFiniteError


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def street_scan(seed=0, n=6000):
    """Walls, poles and ground at irregular places: structure that differs from sector to sector."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi, n)
    rho = rng.uniform(4.5, 75.0, n)  # ring 0 (0-4 m) is left to hand-placed points
    height = np.where(rng.random(n) < 0.3, rng.uniform(0, 8, n) * (1 + np.sin(3 * theta) ** 2), -1.7)
    height += 2.0 * np.cos(theta * 5 + rho / 10)
    return np.stack([rho * np.cos(theta), rho * np.sin(theta), height], axis=1)


def reference_image(points, config):
    image = np.zeros((config.rings, config.sectors))
    for x, y, z in points:
        rho = np.hypot(x, y)
        if rho >= config.max_range or rho == 0:
            continue
        theta = np.degrees(np.arctan2(y, x)) % 360.0
        i = min(int(rho // (config.max_range / config.rings)), config.rings - 1)
        j = min(int(theta // (360.0 / config.sectors)), config.sectors - 1)
        image[i, j] = max(image[i, j], max(z + config.lidar_height, 0.0))
    return image


def reference_distance(q, c):
    # The paper's column-wise cosine distance, minimised over every column shift (sectors empty in either skipped).
    best, best_shift = np.inf, 0
    for n in range(q.shape[1]):
        rolled = np.roll(c, n, axis=1)
        terms = []
        for j in range(q.shape[1]):
            a, b = q[:, j], rolled[:, j]
            if np.linalg.norm(a) > 0 and np.linalg.norm(b) > 0:
                terms.append(1 - a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
        d = np.mean(terms) if terms else 1.0
        if d < best:
            best, best_shift = d, n
    return best, best_shift


def test_image_matches_a_per_point_reference():
    config = ScanContextConfig()
    points = street_scan(n=3000)
    points[:5] = [[100.0, 0, 3], [0, 0, 5], [3.9, 0.0, -5.0], [3.9, 0.01, 1.0], [-79.9, -0.01, 0.0]]
    image = scan_context(points, config)
    np.testing.assert_allclose(image, reference_image(points, config), rtol=1e-6)
    assert image[0, 0] == pytest.approx(3.0)  # the taller of the two points in ring 0, sector 0
    assert image.shape == (20, 60)


def test_ring_keys_match_their_definitions():
    image = scan_context(street_scan())
    np.testing.assert_allclose(ring_key(image), [(row > 0).sum() / 60 for row in image])
    np.testing.assert_allclose(ring_key(image, "mean"), image.mean(axis=1), rtol=1e-6)
    np.testing.assert_allclose(ring_key(np.stack([image, image]))[1], ring_key(image))


def test_distance_matches_the_brute_force_definition():
    config = ScanContextConfig()
    q, c = scan_context(street_scan(1)), scan_context(street_scan(2) @ rot_z(40).T)
    distance, yaw = scan_context_distance(q, c, config)
    ref, shift = reference_distance(q.astype(float), c.astype(float))
    assert distance == pytest.approx(ref, abs=1e-9)
    assert np.degrees(yaw) == pytest.approx(((-shift * 6 + 180) % 360) - 180)
    same, same_yaw = scan_context_distance(q, q, config)
    assert same == pytest.approx(0.0, abs=1e-12) and same_yaw == 0.0


@pytest.mark.parametrize("fast_align", [False, True])
@pytest.mark.parametrize("rotation_deg", [30, -42, 174])
def test_yaw_sign_convention(rotation_deg, fast_align):
    # query = candidate rotated by +a, so Rz(yaw) @ p_query = p_candidate needs yaw = -a (a multiple of 6 deg).
    config = ScanContextConfig(fast_align=fast_align)
    candidate = street_scan(4)
    query = candidate @ rot_z(rotation_deg).T
    distance, yaw = scan_context_distance(scan_context(query, config), scan_context(candidate, config), config)
    assert distance < 1e-6
    assert np.degrees(yaw) == pytest.approx(-rotation_deg, abs=1e-6)
    aligned = query @ rot_z(np.degrees(yaw)).T
    np.testing.assert_allclose(aligned, candidate, atol=1e-9)


def test_descriptor_interface_and_bad_input():
    sc = load_descriptor("scancontext", lidar_height=1.73)
    points = street_scan()
    desc = sc.describe(points)
    assert desc.shape == (sc.dim,) == (1200,) and desc.dtype == np.float32
    assert sc.retrieval_key(desc).shape == (sc.key_dim,) == (20,)
    assert sc.describe_many([(points, None), (points, None)]).shape == (2, 1200)
    assert sc.distance(desc, desc)[0] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(EmptyScanError):
        sc.describe(np.zeros((0, 3)))
    with pytest.raises(EmptyScanError, match="80 m"):
        sc.describe(np.array([[90.0, 0, 0], [0, -85.0, 1]]))
    bad = points.copy()
    bad[0, 2] = np.inf
    with pytest.raises(NonFiniteError, match="scan 1 of the batch"):
        sc.describe_many([(points, None), (bad, None)])


def kitti_points(root, seq, frame):
    scan = np.fromfile(root / "kitti" / "sequences" / seq / "velodyne" / f"{frame:06d}.bin", np.float32)
    return scan.reshape(-1, 4)[:, :3]


def test_kitti_consecutive_frames_are_closer_than_other_sequences(test_data):
    sc = load_descriptor("scancontext", lidar_height=1.73)
    d00 = [sc.describe(kitti_points(test_data, "00", i)) for i in (0, 1)]
    d05 = sc.describe(kitti_points(test_data, "05", 0))
    consecutive, _ = sc.distance(d00[1], d00[0])
    across, _ = sc.distance(d05, d00[0])
    assert consecutive < across
    assert consecutive < 0.2 < across


def test_kitti_yaw_of_a_rotated_scan_is_within_one_sector(test_data):
    sc = load_descriptor("scancontext", lidar_height=1.73)
    points = kitti_points(test_data, "00", 3)
    query = points @ rot_z(-30.0).T  # query frame turned +30 deg: T_candidate_query has yaw +30 deg
    distance, yaw = sc.distance(sc.describe(query), sc.describe(points))
    assert abs(np.degrees(yaw) - 30.0) <= 6.0
    assert distance < 0.05
