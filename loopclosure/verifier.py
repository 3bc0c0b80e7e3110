"""Geometric verification of loop candidates: small_gicp GICP between the query and the candidate scan.

Revisits often happen in the opposite direction and with drift, so registration starts from several
initial guesses: the descriptor's yaw estimate (Scan Context gives the yaw of ``T_match_query``), the
odometry's guess when the caller has one, and a fixed set of yaws (0, 90, 180, 270 degrees by default). A
coarse GICP pass (sparser cloud, wide correspondence distance) runs from each in that order, stopping early
once one fits clearly; the guess whose result puts the most query points close to the match cloud wins and
gets a fine pass on the full downsampled cloud with a tight correspondence distance. The
candidate is accepted when that fine pass converged, enough query points lie within ``inlier_distance_m`` of
the match cloud (``inlier_ratio``), the RMSE of those inliers' point-to-plane distances is small, and the fit
is not degenerate (the translation is constrained in every direction, see ``translation_conditioning``).

The information matrix is small_gicp's Gauss-Newton Hessian ``H`` of the fine pass. small_gicp linearises
``T_target_source * Exp(xi)`` with ``xi = [rotation, translation]`` (checked against finite differences of
the GICP residuals on the real registration pair), which is GTSAM's Pose3 tangent order and perturbation side,
so ``H`` needs no reordering. It is scaled by ``information_scale``: GICP treats every point residual as
independent with plane-normalised covariances, which on a few thousand points claims millimetre accuracy; the
default scale brings a typical keyframe to a few centimetres and about half a degree.

Each keyframe keeps only its voxel-downsampled cloud (`downsample`). The GICP preparation (covariances,
normals, KdTree, and the same for the coarse copy) is made when a verification first needs the cloud and kept
in a cache of the ``prepared_cache_size`` most recently used ones: most keyframes never take part in a
verification, and a prepared HDL-64E keyframe holds about 3.5 MB (4 GB over the 1,200 keyframes of a KITTI 00
length run).

small_gicp's voxel grid packs each voxel coordinate in 21 bits, so it cannot place a point more than
``2**20 - 1`` voxels from the origin (about 524 km at 0.5 m) and prints a line to stderr for each such point.
Those points (a corrupted scan, a wrong dtype) are dropped before it with a `DroppedPointsWarning` counting them.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import small_gicp
from pydantic import Field

from loopclosure.types import LoopConstraint
from odometry.base.config import YamlConfig
from odometry.base.errors import DroppedPointsWarning
from odometry.base.geometry import transform_points, yaw_pose

#: Voxels from the origin that small_gicp's 21-bit voxel coordinates reach.
VOXEL_GRID_HALF_WIDTH = 2**20 - 1


class VerifierConfig(YamlConfig):
    """ICP verification of loop candidates."""

    kind = "verifier config"

    voxel_size: float = Field(0.5, gt=0, description="voxel size (m) of the downsampled cloud used for ICP")
    num_neighbors: int = Field(10, ge=5, description="neighbours for the per-point GICP covariances")
    min_points: int = Field(100, ge=10, description="downsampled points a cloud needs to be registered at all")
    # 1.5 m and 10 iterations instead of 1.0 m and 20 cost 33-45 % less verification time, with the same
    # verdicts and poses within 0.7 mm, on the 81 MinkUNeXt-SI candidates of KITTI 00's route's first 1,600 frames.
    coarse_voxel_size: float = Field(1.5, gt=0, description="voxel size (m) of the sparser cloud of the coarse passes")
    coarse_max_correspondence_m: float = Field(2.0, gt=0, description="correspondence distance of coarse passes")
    coarse_inlier_distance_m: float = Field(1.0, gt=0, description="inlier distance ranking the coarse results")
    early_stop_inlier_ratio: float = Field(
        0.55, ge=0, le=1, description="a coarse result with this coarse inlier ratio ends the search over guesses"
    )
    fine_max_correspondence_m: float = Field(0.5, gt=0, description="correspondence distance of the fine pass")
    max_iterations: int = Field(20, ge=1, description="GICP iterations of the fine pass")
    coarse_max_iterations: int = Field(
        10, ge=1, description="GICP iterations of each coarse pass (it only ranks the starts; the fine pass converges)"
    )
    yaw_hypotheses_deg: list[float] = Field(
        [0.0, 90.0, 180.0, 270.0], description="fixed initial yaws (degrees) tried besides the descriptor's"
    )
    use_descriptor_yaw: bool = Field(True, description="try the descriptor's yaw estimate first when it has one")
    duplicate_yaw_deg: float = Field(
        20.0, ge=0, description="a fixed yaw this close to an already tried guess is skipped"
    )
    inlier_distance_m: float = Field(0.5, gt=0, description="query points this close to the match are inliers")
    min_inlier_ratio: float = Field(0.3, ge=0, le=1, description="accepted only with this share of inliers")
    min_inliers: int = Field(100, ge=1, description="accepted only with at least this many inliers")
    max_rmse_m: float = Field(
        0.2, gt=0, description="accepted only when the RMSE of the inliers' point-to-plane distances is below this"
    )
    min_conditioning: float = Field(
        0.1,
        ge=0,
        le=1,
        description="accepted only when the translation information's smallest/largest eigenvalue ratio is above "
        "this (a fit that slides along a corridor or a ground-dominated scan is degenerate)",
    )
    information_scale: float = Field(
        3e-3, gt=0, description="information = scale * GICP Hessian (see module docstring)"
    )
    min_information: float = Field(
        1e-6, gt=0, description="eigenvalue floor keeping the information positive definite in degenerate scenes"
    )
    num_threads: int = Field(1, ge=1, description="threads small_gicp may use")
    prepared_cache_size: int = Field(
        64, ge=2, description="prepared clouds (covariances, KdTree) kept; others are prepared again when needed"
    )


@dataclass
class PreparedCloud:
    """A downsampled cloud ready for GICP (None members when it has too few points)."""

    points: np.ndarray
    cloud: small_gicp.PointCloud | None
    tree: small_gicp.KdTree | None
    normals: np.ndarray | None = None
    coarse: PreparedCloud | None = None  # a sparser copy for the coarse passes over many initial guesses

    @property
    def usable(self) -> bool:
        return self.cloud is not None

    def coarse_or_self(self) -> PreparedCloud:
        return self.coarse if self.coarse is not None and self.coarse.usable else self


@dataclass
class Registration:
    """Outcome of registering a query cloud to a match cloud."""

    T_match_query: np.ndarray
    information: np.ndarray
    converged: bool
    num_inliers: int
    inlier_ratio: float
    rmse: float
    yaw_init: float
    conditioning: float


class Verifier:
    """Registers candidate pairs and decides whether they are loops; caches prepared clouds by keyframe id."""

    def __init__(self, config: VerifierConfig | None = None):
        self.config = config or VerifierConfig()
        self._clouds: dict[int, np.ndarray] = {}
        self._prepared: OrderedDict[int, PreparedCloud] = OrderedDict()

    def downsample(
        self, points: np.ndarray, intensity: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """A raw scan's keyframe cloud: the (M, 3) float32 centroids of small_gicp's voxel grid over its finite
        points and, with ``intensity``, the (M,) float32 mean intensity of the points in each voxel.

        The one voxelisation of a keyframe: ICP registers it, the map file stores it, a SLAM map draws it.
        """
        usable = self._usable_rows(points)
        xyz = _rows(_xyz(points), usable)
        values = None if intensity is None else _rows(np.asarray(intensity, dtype=np.float64).reshape(-1), usable)
        if len(xyz) < self.config.min_points:
            return xyz.astype(np.float32), None if values is None else values.astype(np.float32)
        grid = small_gicp.voxelgrid_sampling(xyz, self.config.voxel_size, self.config.num_threads)
        centroids = np.asarray(grid.points())[:, :3]
        if values is not None:
            values = voxel_means(xyz, values, centroids, self.config.voxel_size).astype(np.float32)
        return centroids.astype(np.float32), values

    def prepare(self, cloud: np.ndarray) -> PreparedCloud:
        """Prepare a downsampled cloud (`downsample`'s, a keyframe's ``cloud``) for GICP: covariances, normals,
        KdTree and the coarse copy."""
        fine = _prepare_one(_rows(_xyz(cloud), self._usable_rows(cloud)), self.config)
        if fine.usable:
            coarse = small_gicp.voxelgrid_sampling(fine.points, self.config.coarse_voxel_size, self.config.num_threads)
            fine.coarse = _prepare_one(np.asarray(coarse.points())[:, :3], self.config)
        return fine

    def _usable_rows(self, points: np.ndarray) -> np.ndarray | None:
        """The finite points that fit small_gicp's voxel grid at both voxel sizes (see the module docstring), as a
        row mask; None when every row is usable."""
        xyz = _xyz(points)
        limit = VOXEL_GRID_HALF_WIDTH * min(self.config.voxel_size, self.config.coarse_voxel_size)
        # The common case in two reductions over the whole array, no per-row pass: NaN fails the bound too.
        if len(xyz) == 0 or max(xyz.max(), -xyz.min()) < limit:
            return None
        usable = np.all(np.isfinite(xyz), axis=1)
        finite = xyz[usable]
        if len(finite) == 0 or max(finite.max(), -finite.min()) < limit:
            return usable
        inside = np.abs(xyz).max(axis=1) < limit
        if not inside[usable].all():
            warnings.warn(
                f"dropped {int((usable & ~inside).sum())} of {int(usable.sum())} points farther than {limit:.0f} m "
                "from the sensor: outside the ICP voxel grid",
                DroppedPointsWarning,
                stacklevel=3,
            )
        return usable & inside

    def add(self, id: int, cloud: np.ndarray) -> None:
        """Keep keyframe ``id``'s downsampled cloud (from `downsample`); it is prepared when first verified."""
        self._clouds[id] = cloud
        self._prepared.pop(id, None)

    def get(self, id: int) -> PreparedCloud:
        """Keyframe ``id``'s prepared cloud, from the cache or prepared now."""
        prepared = self._prepared.get(id)
        if prepared is None:
            prepared = self._prepared[id] = self.prepare(self._clouds[id])
            if len(self._prepared) > self.config.prepared_cache_size:
                self._prepared.popitem(last=False)
        else:
            self._prepared.move_to_end(id)
        return prepared

    def initial_guesses(
        self, yaw: float | None = None, guess: np.ndarray | None = None
    ) -> list[tuple[float, np.ndarray]]:
        """(yaw, T_match_query) starting points: descriptor yaw, the caller's guess, then the fixed yaws."""
        guesses: list[tuple[float, np.ndarray]] = []
        if yaw is not None and self.config.use_descriptor_yaw:
            guesses.append((float(yaw), yaw_pose(yaw)))
        if guess is not None:
            guesses.append((float(np.arctan2(guess[1, 0], guess[0, 0])), np.asarray(guess, dtype=np.float64)))
        tried = [g[0] for g in guesses]
        for deg in self.config.yaw_hypotheses_deg:
            fixed = float(np.radians(deg))
            if all(_angle_gap(fixed, t) >= np.radians(self.config.duplicate_yaw_deg) for t in tried):
                guesses.append((fixed, yaw_pose(fixed)))
                tried.append(fixed)
        return guesses

    def register(
        self, query: PreparedCloud, match: PreparedCloud, guesses: list[tuple[float, np.ndarray]]
    ) -> Registration | None:
        """Coarse GICP from every guess, a fine pass from the best; None when a cloud is unusable."""
        if not (query.usable and match.usable) or not guesses:
            return None
        cfg = self.config
        q_coarse, m_coarse = query.coarse_or_self(), match.coarse_or_self()
        best_T, best_yaw, best_ratio = None, 0.0, -1.0
        for yaw, T_init in guesses:
            coarse = self._align(q_coarse, m_coarse, T_init, cfg.coarse_max_correspondence_m, cfg.coarse_max_iterations)
            count, _ = self._inliers(q_coarse, m_coarse, coarse.T_target_source, cfg.coarse_inlier_distance_m)
            ratio = count / len(q_coarse.points)
            if ratio > best_ratio:
                best_T, best_yaw, best_ratio = coarse.T_target_source, yaw, ratio
            if ratio >= cfg.early_stop_inlier_ratio:
                break  # guesses are ordered best-informed first; a clear fit needs no further starts
        fine = self._align(query, match, best_T, cfg.fine_max_correspondence_m, cfg.max_iterations)
        T = np.asarray(fine.T_target_source)
        count, plane_dist = self._inliers(query, match, T, cfg.inlier_distance_m)
        rmse = float(np.sqrt(np.mean(plane_dist**2))) if count else float("nan")
        return Registration(
            T_match_query=T,
            information=self._information(np.asarray(fine.H)),
            converged=bool(fine.converged),
            num_inliers=count,
            inlier_ratio=count / len(query.points),
            rmse=rmse,
            yaw_init=best_yaw,
            conditioning=translation_conditioning(np.asarray(fine.H)),
        )

    def verify(
        self,
        query_id: int,
        match_id: int,
        descriptor_distance: float = float("nan"),
        yaw: float | None = None,
        guess: np.ndarray | None = None,
        query: PreparedCloud | None = None,
    ) -> LoopConstraint:
        """Register keyframe ``query_id`` to keyframe ``match_id`` and judge the result.

        ``query``: the query's prepared cloud when it is not one of this verifier's keyframes (a keyframe of
        another map, a scan to relocalise); ``query_id`` then only labels the constraint.
        """
        query = self.get(query_id) if query is None else query
        reg = self.register(query, self.get(match_id), self.initial_guesses(yaw, guess))
        if reg is None:
            return _constraint(query_id, match_id, descriptor_distance, None, "too few points")
        return _constraint(query_id, match_id, descriptor_distance, reg, self.judge(reg))

    def judge(self, reg: Registration) -> str:
        """``"accepted"`` or why the registration does not prove a loop."""
        cfg = self.config
        # Overlap first: two scans of different places share few points, converged or not, and saying so tells
        # more than that GICP ran out of iterations.
        if reg.inlier_ratio < cfg.min_inlier_ratio or reg.num_inliers < cfg.min_inliers:
            return f"low overlap (inlier ratio {reg.inlier_ratio:.2f}, {reg.num_inliers} inliers)"
        if not reg.converged:
            return "not converged"
        if not reg.rmse <= cfg.max_rmse_m:
            return f"high rmse ({reg.rmse:.3f} m > {cfg.max_rmse_m:g} m)"
        if not reg.conditioning >= cfg.min_conditioning:
            return f"degenerate (translation conditioning {reg.conditioning:.3f} < {cfg.min_conditioning:g})"
        return "accepted"

    def _align(self, query: PreparedCloud, match: PreparedCloud, T_init: np.ndarray, max_corr: float, iterations: int):
        return small_gicp.align(
            match.cloud,
            query.cloud,
            match.tree,
            T_init,
            registration_type="GICP",
            max_correspondence_distance=max_corr,
            num_threads=self.config.num_threads,
            max_iterations=iterations,
        )

    def _inliers(
        self, query: PreparedCloud, match: PreparedCloud, T: np.ndarray, distance: float
    ) -> tuple[int, np.ndarray]:
        """Query points within the inlier distance of their nearest match point: count, point-to-plane distances.

        Point-to-plane, not point-to-point: two voxel grids of the same surface sample it at different places, so
        nearest-point distances stay around half a voxel even for a perfect fit, while the distance along the
        match surface's normal goes to the sensor noise.
        """
        moved = transform_points(np.asarray(T), query.points)
        nearest, sq = match.tree.batch_nearest_neighbor_search(moved, self.config.num_threads)
        nearest = np.asarray(nearest, dtype=np.int64).reshape(-1)
        inside = (np.asarray(sq, dtype=np.float64).reshape(-1) <= distance**2) & (nearest >= 0)
        offsets = moved[inside] - match.points[nearest[inside]]
        return int(inside.sum()), np.abs(np.einsum("ij,ij->i", offsets, match.normals[nearest[inside]]))

    def _information(self, H: np.ndarray) -> np.ndarray:
        sym = 0.5 * (H + H.T) * self.config.information_scale
        values, vectors = np.linalg.eigh(sym)
        return (vectors * np.maximum(values, self.config.min_information)) @ vectors.T


def _constraint(
    query_id: int, match_id: int, descriptor_distance: float, reg: Registration | None, reason: str
) -> LoopConstraint:
    """The one place a `LoopConstraint` is made from a registration (None: it never registered)."""
    if reg is None:
        return LoopConstraint(
            query_id=query_id,
            match_id=match_id,
            relative_pose=np.eye(4),
            information=np.zeros((6, 6)),
            descriptor_distance=float(descriptor_distance),
            rmse=float("nan"),
            inlier_ratio=0.0,
            yaw_init=0.0,
            accepted=False,
            reason=reason,
        )
    return LoopConstraint(
        query_id=query_id,
        match_id=match_id,
        relative_pose=reg.T_match_query,
        information=reg.information,
        descriptor_distance=float(descriptor_distance),
        rmse=reg.rmse,
        inlier_ratio=reg.inlier_ratio,
        yaw_init=reg.yaw_init,
        accepted=reason == "accepted",
        reason=reason,
        num_inliers=reg.num_inliers,
    )


def translation_conditioning(H: np.ndarray) -> float:
    """Smallest over largest eigenvalue of the translation information with the rotation marginalised out.

    Near 0 when the fit leaves a direction free (a corridor, a scan that is mostly ground): such a fit can slide
    metres with many points still close to a surface, so its inlier ratio proves nothing.
    """
    H = 0.5 * (H + H.T)
    try:
        marginal = H[3:, 3:] - H[3:, :3] @ np.linalg.solve(H[:3, :3], H[:3, 3:])
    except np.linalg.LinAlgError:
        return 0.0
    values = np.linalg.eigvalsh(marginal)
    return float(values[0] / values[-1]) if values[-1] > 0 else 0.0


def _prepare_one(points: np.ndarray, config: VerifierConfig) -> PreparedCloud:
    points = np.ascontiguousarray(points, dtype=np.float64)
    if len(points) < config.min_points:
        return PreparedCloud(points, None, None)
    cloud = small_gicp.PointCloud(points)
    tree = small_gicp.KdTree(cloud, config.num_threads)
    small_gicp.estimate_normals_covariances(cloud, tree, config.num_neighbors, config.num_threads)
    return PreparedCloud(points, cloud, tree, np.asarray(cloud.normals())[:, :3].copy())


def _rows(values: np.ndarray, usable: np.ndarray | None) -> np.ndarray:
    """The usable rows of ``values`` (`Verifier._usable_rows`): all of them, uncopied, for None."""
    return values if usable is None else values[usable]


def _xyz(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.size == 0:
        return np.zeros((0, 3))
    return np.ascontiguousarray(points.reshape(len(points), -1)[:, :3])


def voxel_means(points: np.ndarray, values: np.ndarray, centroids: np.ndarray, voxel_size: float) -> np.ndarray:
    """The mean of ``values`` over the points of each voxel that a centroid of ``centroids`` lies in.

    The voxel of a point is ``floor(p * (1 / voxel_size))``, small_gicp's own rule, so the cells are those its
    voxel grid averaged (points within its grid, `VOXEL_GRID_HALF_WIDTH` voxels of the origin). A centroid that
    rounding puts just across a cell face takes its nearest point's cell.
    """
    inverse = 1.0 / voxel_size
    unique, group = np.unique(voxel_keys(points, inverse), return_inverse=True)
    means = np.bincount(group, weights=values, minlength=len(unique)) / np.bincount(group, minlength=len(unique))
    queries = voxel_keys(centroids, inverse)
    found = np.minimum(np.searchsorted(unique, queries), len(unique) - 1)
    missing = unique[found] != queries
    if missing.any():
        from scipy.spatial import cKDTree

        found[missing] = group[cKDTree(points).query(centroids[missing])[1]]
    return means[found]


def voxel_keys(points: np.ndarray, inverse: float) -> np.ndarray:
    """One int64 per point naming its voxel ``floor(p * inverse)``: 21 bits per axis, packed as small_gicp packs
    them (so sorted keys come in the order of its voxel grid's centroids)."""
    cells = np.floor(points * inverse).astype(np.int64) + (VOXEL_GRID_HALF_WIDTH + 1)
    return cells[:, 0] | (cells[:, 1] << 21) | (cells[:, 2] << 42)


def _angle_gap(a: float, b: float) -> float:
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)
