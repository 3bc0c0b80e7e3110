import gtsam
import numpy as np
import pytest
import small_gicp
from _loop_world import scan, world
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from loopclosure.verifier import Verifier, VerifierConfig
from odometry.base.geometry import invert, make_pose, rotation_angle, transform_points, yaw_pose


def read_binary_ply(path) -> np.ndarray:
    """x y z (+ float properties) of a binary little-endian PLY with float32 vertex properties only."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    assert "format binary_little_endian 1.0" in header
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    props = [line.split() for line in header if line.startswith("property")]
    assert all(p[1] == "float" for p in props)
    return np.frombuffer(data[end:], dtype="<f4", count=count * len(props)).reshape(count, len(props))


@pytest.fixture(scope="module")
def real_pair(test_data):
    folder = test_data / "registration"
    source = read_binary_ply(folder / "source.ply")[:, :3].astype(np.float64)
    target = read_binary_ply(folder / "target.ply")[:, :3].astype(np.float64)
    return source, target, np.loadtxt(folder / "T_target_source.txt")


def prepared(verifier, points):
    """A raw scan downsampled and prepared for GICP, as the loop closer does for a keyframe."""
    return verifier.prepare(verifier.downsample(points)[0])


def pose_error(A, B):
    E = invert(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E)))


@pytest.mark.parametrize(
    "offset",
    [make_pose(Rotation.from_euler("z", 10, degrees=True).as_matrix(), [1.0, 0.5, 0.1]), yaw_pose(np.pi)],
    ids=["1m-10deg", "180deg"],
)
def test_recovers_the_reference_transform_of_the_real_pair(real_pair, offset):
    source, target, T_ref = real_pair
    # move the source scan so that its true pose in the target frame is T_ref @ offset: a 1 m / 10 deg error
    # (or a reversed revisit) for a start at identity
    moved_source = transform_points(invert(offset), source)
    verifier = Verifier()
    reg = verifier.register(prepared(verifier, moved_source), prepared(verifier, target), verifier.initial_guesses())
    assert verifier.judge(reg) == "accepted"
    t_err, r_err = pose_error(reg.T_match_query, T_ref @ offset)
    assert t_err < 0.05 and r_err < 0.5
    assert reg.inlier_ratio > 0.7


def test_descriptor_yaw_is_tried_first_and_suffices(real_pair):
    source, target, T_ref = real_pair
    offset = yaw_pose(np.radians(135.0))
    verifier = Verifier(VerifierConfig(yaw_hypotheses_deg=[]))  # only the descriptor's guess
    yaw = float(np.arctan2((T_ref @ offset)[1, 0], (T_ref @ offset)[0, 0]))
    guesses = verifier.initial_guesses(yaw=yaw)
    assert len(guesses) == 1
    reg = verifier.register(
        prepared(verifier, transform_points(invert(offset), source)), prepared(verifier, target), guesses
    )
    assert verifier.judge(reg) == "accepted"
    assert pose_error(reg.T_match_query, T_ref @ offset)[0] < 0.05


def test_rejects_unrelated_scans(real_pair):
    source, target, _ = real_pair
    # the target mirrored and shifted is a plausible outdoor scan of another place
    other = target * np.array([-1.0, 1.0, 1.0]) + np.array([30.0, -20.0, 0.0])
    verifier = Verifier()
    reg = verifier.register(prepared(verifier, source), prepared(verifier, other), verifier.initial_guesses())
    assert verifier.judge(reg).startswith("low overlap")


def test_hessian_is_rotation_first_like_gtsam(real_pair):
    """small_gicp's H against finite differences of the whitened GICP residuals under T * Exp(xi)."""
    source, target, T_ref = real_pair
    tgt, tree = small_gicp.preprocess_points(target, 0.5)
    src, _ = small_gicp.preprocess_points(source, 0.5)
    result = small_gicp.align(tgt, src, tree, T_ref, max_correspondence_distance=1.0, max_iterations=30)
    T = np.asarray(result.T_target_source)
    p_src, p_tgt = np.asarray(src.points())[:, :3], np.asarray(tgt.points())[:, :3]
    c_src, c_tgt = np.asarray(src.covs())[:, :3, :3], np.asarray(tgt.covs())[:, :3, :3]
    nearest, sq = tree.batch_nearest_neighbor_search(transform_points(T, p_src))
    nearest, inl = np.asarray(nearest), np.asarray(sq) < 1.0

    def whitened(pose):
        R = pose[:3, :3]
        residual = p_tgt[nearest[inl]] - transform_points(pose, p_src[inl])
        cov = c_tgt[nearest[inl]] + np.einsum("ij,njk,lk->nil", R, c_src[inl], R)
        L = np.linalg.cholesky(np.linalg.inv(cov))
        return np.einsum("nji,nj->ni", L, residual).ravel()

    base, step = whitened(T), 1e-6
    J = np.column_stack(
        [(whitened(T @ gtsam.Pose3.Expmap(np.eye(6)[k] * step).matrix()) - base) / step for k in range(6)]
    )
    H = np.asarray(result.H)
    scale = np.abs(H).max()
    assert np.abs(H - J.T @ J).max() / scale < 0.03
    swap = [3, 4, 5, 0, 1, 2]
    assert np.abs(H[np.ix_(swap, swap)] - J.T @ J).max() / scale > 0.3  # translation-first would not match


@pytest.fixture(scope="module")
def synthetic_pair():
    points = world(seed=3)
    rng = np.random.default_rng(0)
    match_pose = yaw_pose(0.3, [10.0, 0.0, 0.0])
    query_pose = match_pose @ yaw_pose(np.radians(170.0), [1.5, -0.8, 0.0])
    return scan(points, query_pose, rng), scan(points, match_pose, rng), invert(match_pose) @ query_pose


def test_synthetic_reversed_revisit_and_information(synthetic_pair):
    query, match, T_true = synthetic_pair
    verifier = Verifier()
    verifier.add(1, verifier.downsample(query)[0])
    verifier.add(0, verifier.downsample(match)[0])
    con = verifier.verify(1, 0, descriptor_distance=0.1)
    assert con.accepted and con.reason == "accepted"
    t_err, r_err = pose_error(con.relative_pose, T_true)
    assert t_err < 0.1 and r_err < 0.5
    info = con.information
    np.testing.assert_allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0
    assert not np.allclose(info, np.eye(6))
    # a query with a third of the points: fewer inliers, less information in every direction
    sparse = Verifier()
    sparse.add(1, verifier.get(1).points[::3])
    sparse.add(0, verifier.get(0).points)
    weak = sparse.verify(1, 0)
    assert weak.num_inliers < con.num_inliers
    assert np.linalg.eigvalsh(info - weak.information).min() > -1e-6 * np.abs(info).max()
    assert np.trace(weak.information) < 0.6 * np.trace(info)


def test_bounded_cache_of_prepared_clouds_gives_the_same_verifications(synthetic_pair):
    query, match, _ = synthetic_pair
    rng = np.random.default_rng(4)
    clouds = [query, match] + [match + rng.normal(0.0, 0.02, match.shape) for _ in range(3)]
    unbounded, bounded = Verifier(), Verifier(VerifierConfig(prepared_cache_size=2))
    for verifier in (unbounded, bounded):
        for id, cloud in enumerate(clouds):
            verifier.add(id, verifier.downsample(cloud)[0])
    pairs = [(0, 1), (0, 2), (3, 4), (0, 1), (2, 3)]
    for query_id, match_id in pairs:  # each pair after the first needs at least one cloud prepared again
        a, b = unbounded.verify(query_id, match_id), bounded.verify(query_id, match_id)
        assert a.accepted == b.accepted and a.num_inliers == b.num_inliers
        np.testing.assert_array_equal(a.relative_pose, b.relative_pose)
        np.testing.assert_array_equal(a.information, b.information)
    assert len(bounded._prepared) == 2 and list(bounded._prepared) == [2, 3]  # the two used last
    assert len(unbounded._prepared) == len(clouds)


def test_empty_and_degenerate_clouds_are_rejected_with_a_reason(synthetic_pair):
    query, match, _ = synthetic_pair
    verifier = Verifier()
    verifier.add(0, verifier.downsample(match)[0])
    verifier.add(1, verifier.downsample(np.zeros((0, 3)))[0])
    verifier.add(2, verifier.downsample(np.repeat([[50.0, 0.0, 0.0]], 500, axis=0))[0])  # all returns in one voxel
    for query_id in (1, 2):
        con = verifier.verify(query_id, 0)
        assert not con.accepted
        assert con.reason == "too few points"
        assert np.all(con.information == 0)


def test_a_fit_that_can_slide_is_rejected_as_degenerate():
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-20, 20, (6000, 2)), rng.normal(-1.8, 0.02, 6000)])
    # two walls along x only: a corridor, the fit is free along it
    walls = np.column_stack([rng.uniform(-20, 20, 3000), np.repeat([-4.0, 4.0], 1500), rng.uniform(-1.8, 2.0, 3000)])
    corridor = np.vstack([ground, walls])
    verifier = Verifier()
    for cloud in (ground, corridor):
        reg = verifier.register(
            prepared(verifier, cloud), prepared(verifier, cloud + [5.0, 0.0, 0.0]), verifier.initial_guesses()
        )
        assert reg.inlier_ratio > 0.7 and reg.rmse < 0.05  # overlap and rmse alone would accept it
        assert reg.conditioning < verifier.config.min_conditioning
        assert verifier.judge(reg) != "accepted"
    assert verifier.judge(reg).startswith("degenerate")  # the corridor converges, and is still rejected


def test_real_pair_is_well_conditioned(real_pair):
    source, target, T_ref = real_pair
    verifier = Verifier()
    reg = verifier.register(prepared(verifier, source), prepared(verifier, target), [(0.0, T_ref)])
    assert reg.conditioning > 3 * verifier.config.min_conditioning


def test_keyframe_cloud_is_the_voxel_centroids_with_each_voxels_mean_intensity(real_pair):
    source, _, _ = real_pair
    intensity = np.random.default_rng(4).uniform(0.0, 255.0, len(source))
    verifier = Verifier()
    cloud, cloud_intensity = verifier.downsample(source, intensity)
    np.testing.assert_array_equal(cloud, verifier.downsample(source)[0])  # intensity does not change the grid
    # Brute force: every occupied voxel's mean point and mean intensity; each centroid is one of those means.
    # (Cells as small_gicp computes them, p * (1 / voxel), which can differ from p / voxel in the last bit.)
    cells = {}
    for point, value, cell in zip(
        source, intensity, np.floor(source * (1.0 / verifier.config.voxel_size)), strict=True
    ):
        cells.setdefault(tuple(cell), []).append((point, value))
    means = np.array([np.mean([p for p, _ in members], axis=0) for members in cells.values()])
    values = np.array([np.mean([v for _, v in members]) for members in cells.values()])
    assert len(cloud) == len(cells)
    gap, nearest = cKDTree(means).query(cloud)
    assert gap.max() < 1e-4
    np.testing.assert_allclose(cloud_intensity, values[nearest], rtol=1e-5)


def test_points_beyond_the_voxel_grid_are_dropped_with_a_count_not_printed(capfd):
    """small_gicp packs voxel coordinates in 21 bits and prints a line for every point beyond them."""
    from loopclosure.verifier import VOXEL_GRID_HALF_WIDTH
    from odometry.base.errors import DroppedPointsWarning

    rng = np.random.default_rng(0)
    near = rng.normal(size=(3000, 3)) * 10
    limit = VOXEL_GRID_HALF_WIDTH * 0.5  # the default 0.5 m voxel
    far = np.column_stack([rng.uniform(1.001, 3, 1000) * limit * rng.choice([-1, 1], 1000), rng.normal(size=(1000, 2))])
    verifier = Verifier()
    intensity = rng.uniform(0.0, 1.0, 4000)
    with pytest.warns(DroppedPointsWarning, match=r"dropped 1000 of 4000 points farther than 52428\d m"):
        cloud, cloud_intensity = verifier.downsample(np.vstack([near, far]), intensity)
    assert "voxel coord is out of range" not in capfd.readouterr().err
    near_cloud, near_intensity = verifier.downsample(near, intensity[:3000])
    np.testing.assert_array_equal(cloud, near_cloud)  # the same cloud as the near points alone
    np.testing.assert_array_equal(cloud_intensity, near_intensity)  # with the near points' intensity
