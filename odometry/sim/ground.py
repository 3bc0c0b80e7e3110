"""The road surface under a recorded trajectory, made to agree with the orientations of its poses.

A ground-truth file's heights and orientations do not always tell the same story. KITTI's heights come
from GPS and its orientations from an INS: sequence 08 climbs 14 m over its first 26 m of road while the
camera's pitch stays under 1 deg. A world built under those heights puts a 28 deg slope under a level
sensor, which no road has and no scan can be registered to. The rule used to build the world and the
sequence's ground truth instead:

1. The horizontal path and every orientation are kept as the file gives them.
2. The sensor's pitch against its own path is constant (the mount: KITTI's cam0 looks about 1 deg down).
   It is the median, over the moving part of the path, of the path's slope over `TILT_BASELINE_M`
   minus the elevation of the forward axis; a median, so that a stretch of bad heights does not move it.
3. The road surface is a height field on a `GRID_M` grid around the path: the least-squares fit of
   - the slopes along and across the heading that the pitch (plus the mount) and the roll imply
     (`SLOPE_SIGMA`),
   - the file's heights less the mounting height (`HEIGHT_SIGMA`: heights are trusted only over
     distances of several hundred metres, where the orientation's errors add up),
   - a thin-plate smoothness term (`CURVATURE_SIGMA`), which also extends the surface away from the path.
   One surface for the whole file: where the path comes back, both passes drive on the same road.
4. Each pose's height becomes the surface height under it plus `MOUNT_HEIGHT_M`; that trajectory is the
   sequence's ground truth. A surface cannot hold two roads above each other (a bridge over the route):
   there the fit finds one road between them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from odometry.base.geometry import interpolate_poses
from odometry.sim.sensors import MOUNT_HEIGHT_M

GRID_M = 4.0
SAMPLE_M = 2.0
TILT_BASELINE_M = 10.0
SLOPE_SIGMA = 0.005  # 0.3 deg
HEIGHT_SIGMA = 3.0  # m
CURVATURE_SIGMA = 0.004  # 1/m: vertical curves of 250 m radius and gentler


@dataclass(frozen=True)
class GridTerrain:
    """A height field sampled on a regular grid, interpolated bilinearly (heights clamp at the edges)."""

    origin: tuple[float, float]
    step: float
    values: np.ndarray  # (nx, ny)

    def _cells(self, x, y):
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        nx, ny = self.values.shape
        fx = np.clip((x - self.origin[0]) / self.step, 0.0, nx - 1.000001)
        fy = np.clip((y - self.origin[1]) / self.step, 0.0, ny - 1.000001)
        i, j = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        return i, j, fx - i, fy - j

    def height(self, x, y) -> np.ndarray:
        i, j, u, v = self._cells(x, y)
        h = self.values
        bottom = (1 - u) * h[i, j] + u * h[i + 1, j]
        top = (1 - u) * h[i, j + 1] + u * h[i + 1, j + 1]
        return (1 - v) * bottom + v * top

    def gradient(self, x, y) -> np.ndarray:
        """(..., 2) dz/dx, dz/dy."""
        i, j, u, v = self._cells(x, y)
        h = self.values
        dx = ((1 - v) * (h[i + 1, j] - h[i, j]) + v * (h[i + 1, j + 1] - h[i, j + 1])) / self.step
        dy = ((1 - u) * (h[i, j + 1] - h[i, j]) + u * (h[i + 1, j + 1] - h[i + 1, j])) / self.step
        return np.stack([dx, dy], axis=-1)


@dataclass(frozen=True)
class RoadFit:
    """What `fit_road` made of a trajectory: the surface, the consistent poses and how far they moved."""

    terrain: GridTerrain
    poses: np.ndarray
    mount_pitch_deg: float
    height_change_m: np.ndarray  # (N,) new height - file height


def path_samples(stamps: np.ndarray, poses: np.ndarray, spacing: float = SAMPLE_M):
    """Poses every ``spacing`` metres of horizontal travel (stops collapse to one sample)."""
    xy = poses[:, :2, 3]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    moving = np.concatenate([[True], np.diff(s) > 1e-6])
    grid = np.arange(0.0, s[-1] + 1e-9, spacing)
    times = np.interp(grid, s[moving], stamps[moving])
    return grid, interpolate_poses(stamps, poses, times)


def _axis_elevation(axis: np.ndarray) -> np.ndarray:
    return np.arctan2(axis[:, 2], np.linalg.norm(axis[:, :2], axis=1))


def mount_pitch(s: np.ndarray, samples: np.ndarray) -> float:
    """Median of (path slope over `TILT_BASELINE_M`) - (forward axis elevation), radians (rule 2)."""
    lag = max(int(round(TILT_BASELINE_M / SAMPLE_M)), 1)
    if len(s) <= lag:
        return 0.0
    rise = samples[lag:, 2, 3] - samples[:-lag, 2, 3]
    run = np.linalg.norm(samples[lag:, :2, 3] - samples[:-lag, :2, 3], axis=1)
    elevation = _axis_elevation(samples[:, :3, 0])
    middle = 0.5 * (elevation[lag:] + elevation[:-lag])
    use = run > 0.5 * TILT_BASELINE_M
    return float(np.median(np.arctan2(rise[use], run[use]) - middle[use])) if use.any() else 0.0


def _bilinear_rows(fx: np.ndarray, fy: np.ndarray, ny: int):
    """Node indices (K, 4) and the weights of value, d/dx and d/dy (each (K, 4), per grid step)."""
    i, j = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    u, v = fx - i, fy - j
    nodes = np.stack([i * ny + j, (i + 1) * ny + j, i * ny + j + 1, (i + 1) * ny + j + 1], axis=1)
    value = np.stack([(1 - u) * (1 - v), u * (1 - v), (1 - u) * v, u * v], axis=1)
    ddx = np.stack([-(1 - v), 1 - v, -v, v], axis=1)
    ddy = np.stack([-(1 - u), -u, 1 - u, u], axis=1)
    return nodes, value, ddx, ddy


def fit_road(stamps: np.ndarray, poses: np.ndarray, margin_m: float, extra_xy: np.ndarray | None = None) -> RoadFit:
    """The road surface under ``poses`` and the poses moved onto it (see the module docstring).

    ``margin_m``: how far from the path (and from ``extra_xy``, points the world will also cover) the
    surface must reach.
    """
    s, samples = path_samples(stamps, poses)
    tilt = mount_pitch(s, samples)
    xy = samples[:, :2, 3]
    cover = xy if extra_xy is None or len(extra_xy) == 0 else np.vstack([xy, extra_xy])
    step = GRID_M
    origin = cover.min(axis=0) - margin_m - step
    shape = tuple(int(n) for n in np.ceil((cover.max(axis=0) + margin_m + step - origin) / step) + 1)
    nx, ny = shape
    gx, gy = np.meshgrid(origin[0] + step * np.arange(nx), origin[1] + step * np.arange(ny), indexing="ij")
    near, _ = cKDTree(cover).query(np.column_stack([gx.ravel(), gy.ravel()]), distance_upper_bound=margin_m + 2 * step)
    inside = np.isfinite(near).reshape(shape)
    unknown = -np.ones(shape, dtype=np.int64)
    unknown[inside] = np.arange(int(inside.sum()))

    rows, cols, vals, rhs = [], [], [], []

    def add(node_ids: np.ndarray, weights: np.ndarray, target: np.ndarray, sigma: float) -> None:
        """Residual rows (weights . h[node_ids] - target) / sigma, for the rows whose nodes are all fitted."""
        ids = unknown.ravel()[node_ids]
        ok = np.all(ids >= 0, axis=1)
        first = sum(len(r) for r in rhs)
        rows.append(np.repeat(np.arange(first, first + int(ok.sum())), ids.shape[1]))
        cols.append(ids[ok].ravel())
        vals.append((weights[ok] / sigma).ravel())
        rhs.append(target[ok] / sigma)

    fx, fy = (xy[:, 0] - origin[0]) / step, (xy[:, 1] - origin[1]) / step
    nodes, value, ddx, ddy = _bilinear_rows(fx, fy, ny)
    add(nodes, value, samples[:, 2, 3] - MOUNT_HEIGHT_M, HEIGHT_SIGMA)
    for axis, extra in ((0, tilt), (1, 0.0)):
        direction = samples[:, :2, axis]
        direction = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
        slope = np.tan(_axis_elevation(samples[:, :3, axis]) + extra)
        weights = (direction[:, :1] * ddx + direction[:, 1:] * ddy) / step
        add(nodes, weights, slope, SLOPE_SIGMA)
    # Thin plate: second differences along x, along y and across, at every node whose stencil is inside.
    flat = np.arange(nx * ny).reshape(shape)
    curvature = CURVATURE_SIGMA * step**2
    for stencil, weights in (
        ((flat[:-2, :], flat[1:-1, :], flat[2:, :]), (1.0, -2.0, 1.0)),
        ((flat[:, :-2], flat[:, 1:-1], flat[:, 2:]), (1.0, -2.0, 1.0)),
        ((flat[:-1, :-1], flat[1:, :-1], flat[:-1, 1:], flat[1:, 1:]), (1.0, -1.0, -1.0, 1.0)),
    ):
        ids = np.stack([a.ravel() for a in stencil], axis=1)
        add(ids, np.broadcast_to(np.array(weights), ids.shape), np.zeros(len(ids)), curvature)

    matrix = sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(sum(len(r) for r in rhs), int(inside.sum())),
    )
    b = np.concatenate(rhs)
    solution = spsolve((matrix.T @ matrix).tocsc(), matrix.T @ b)
    heights = np.zeros(shape)
    heights[inside] = solution
    # Nodes beyond the margin take the height of the nearest fitted node (queries never need them).
    _, (ii, jj) = ndimage.distance_transform_edt(~inside, return_indices=True)
    terrain = GridTerrain((float(origin[0]), float(origin[1])), step, heights[ii, jj])
    out = poses.copy()
    out[:, 2, 3] = terrain.height(poses[:, 0, 3], poses[:, 1, 3]) + MOUNT_HEIGHT_M
    return RoadFit(terrain, out, float(np.degrees(tilt)), out[:, 2, 3] - poses[:, 2, 3])
