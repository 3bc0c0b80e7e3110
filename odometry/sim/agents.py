"""Moving agents (pedestrians, cars) as oriented boxes driving along polylines.

They are intersected exactly per ray at each ray's firing time, so a car passing the sensor during a
sweep is smeared the way it is in real scans. Only rays whose azimuth points at an agent are tested.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from odometry.sim.layout import Terrain, TownLayout
from odometry.sim.materials import Material
from odometry.sim.world import CURB_HEIGHT_M


@dataclass
class AgentBoxes:
    """K agents moving along polylines, yaw along the motion.

    Pedestrians walk back and forth; cars (``wrap``) drive to the end and start over (their paths end
    beyond the sensor's reach, so the jump is not seen).

    Attributes:
        paths: K polylines (P_k >= 2, 2) of each box's bottom centre, in the order it drives them.
        lift: (K,) height of the bottom face above the terrain.
        speed: (K,) metres per second.
        phase: (K,) metres already travelled at time 0.
        size: (K, 3) length, width, height.
        material: (K,) `Material` ids.
        wrap: (K,) bool, start over at the end instead of turning back.
        terrain: the ground they move on.
    """

    paths: list[np.ndarray]
    lift: np.ndarray
    speed: np.ndarray
    phase: np.ndarray
    size: np.ndarray
    material: np.ndarray
    wrap: np.ndarray
    terrain: Terrain | None
    _arcs: list[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.paths = [np.asarray(path, dtype=np.float64).reshape(-1, 2) for path in self.paths]
        self._arcs = [
            np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]) for p in self.paths
        ]

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def start(self) -> np.ndarray:
        """(K, 2) first point of each path."""
        return np.array([path[0] for path in self.paths]).reshape(-1, 2)

    @classmethod
    def empty(cls) -> AgentBoxes:
        return cls(
            [], np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros(0, int), np.zeros(0, bool), None
        )

    def subset(self, keep: np.ndarray) -> AgentBoxes:
        rows = np.arange(len(self))[keep]
        fields = ("lift", "speed", "phase", "size", "material", "wrap")
        return AgentBoxes(
            [self.paths[k] for k in rows], *(getattr(self, f)[rows] for f in fields), terrain=self.terrain
        )

    def state(self, times: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Bottom-centre positions (T, 3) and unit heading (T, 3) of agent k at ``times``."""
        path, arc = self.paths[k], self._arcs[k]
        length = max(float(arc[-1]), 1e-6)
        period = length if self.wrap[k] else 2.0 * length
        travelled = (self.phase[k] + self.speed[k] * np.asarray(times)) % period
        forward = travelled <= length
        s = np.where(forward, travelled, 2.0 * length - travelled)
        piece = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(path) - 2)
        span = path[piece + 1] - path[piece]
        piece_length = np.maximum(arc[piece + 1] - arc[piece], 1e-6)
        xy = path[piece] + ((s - arc[piece]) / piece_length)[:, None] * span
        direction = span / piece_length[:, None]
        heading = np.where(forward[:, None], direction, -direction)
        z = self.terrain.height(xy[:, 0], xy[:, 1]) + self.lift[k]
        return np.column_stack([xy, z]), np.column_stack([heading, np.zeros(len(heading))])

    def near(self, center: np.ndarray, time: float, radius: float) -> AgentBoxes:
        positions = np.array([self.state(np.array([time]), k)[0][0] for k in range(len(self))])
        if len(positions) == 0:
            return self
        return self.subset(np.linalg.norm(positions[:, :2] - center[:2], axis=1) < radius)

    def intersect(self, origins: np.ndarray, directions: np.ndarray, times: np.ndarray):
        """Nearest agent hit of a sweep's rays, grouped by column.

        Args:
            origins: (C, 3) sensor position per column; directions: (C, B, 3) unit rays; times: (C,).

        Returns (C*B,) distances (inf where no agent is hit), (C*B, 3) normals, (C*B,) materials.
        """
        columns, beams = directions.shape[:2]
        best = np.full(columns * beams, np.inf)
        normals = np.zeros((columns * beams, 3))
        materials = np.zeros(columns * beams, dtype=np.int64)
        azimuth = np.arctan2(directions[:, 0, 1], directions[:, 0, 0])
        mid = float(np.median(times))
        for k in range(len(self)):
            pos, _ = self.state(np.array([mid]), k)
            reach = np.linalg.norm(self.size[k]) / 2 + self.speed[k] * 0.1
            offset = pos[0, :2] - origins[:, :2]
            dist = np.hypot(offset[:, 0], offset[:, 1])
            half_angle = np.where(dist > reach, np.arcsin(np.minimum(reach / np.maximum(dist, 1e-6), 1.0)), np.pi)
            bearing = np.arctan2(offset[:, 1], offset[:, 0])
            gap = np.abs((azimuth - bearing + np.pi) % (2 * np.pi) - np.pi)
            cols = np.flatnonzero(gap <= half_angle + 0.01)
            if len(cols) == 0:
                continue
            rays = (cols[:, None] * beams + np.arange(beams)[None]).ravel()
            col_of_ray = np.repeat(cols, beams)
            d, n = self._box_hit(k, origins[col_of_ray], directions.reshape(-1, 3)[rays], times[col_of_ray])
            better = d < best[rays]
            idx = rays[better]
            best[idx] = d[better]
            normals[idx] = n[better]
            materials[idx] = self.material[k]
        return best, normals, materials

    def _box_hit(self, k: int, origins, directions, times):
        """Slab test against agent k's box at each ray's own time."""
        pos, heading = self.state(times, k)
        half = self.size[k] / 2
        center = pos + np.array([0.0, 0.0, half[2]])
        fx, fy = heading[:, 0], heading[:, 1]
        norm = np.maximum(np.hypot(fx, fy), 1e-9)
        fx, fy = fx / norm, fy / norm
        rel = origins - center
        # Box frame: x along the heading, y left, z up.
        o = np.column_stack([rel[:, 0] * fx + rel[:, 1] * fy, -rel[:, 0] * fy + rel[:, 1] * fx, rel[:, 2]])
        d = np.column_stack(
            [
                directions[:, 0] * fx + directions[:, 1] * fy,
                -directions[:, 0] * fy + directions[:, 1] * fx,
                directions[:, 2],
            ]
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-half - o) * inv
            t2 = (half - o) * inv
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_near <= t_far) & (t_near > 0)
        axis = np.nanargmax(np.minimum(t1, t2), axis=1)
        local = np.zeros((len(o), 3))
        local[np.arange(len(o)), axis] = 1.0
        world = np.column_stack([local[:, 0] * fx - local[:, 1] * fy, local[:, 0] * fy + local[:, 1] * fx, local[:, 2]])
        return np.where(hit, t_near, np.inf), world


def town_agents(
    layout: TownLayout, blocks: list[tuple[int, int]], rng: np.random.Generator, pedestrians: int, vehicles: int
) -> AgentBoxes:
    """Pedestrians on the sidewalks of ``blocks`` and cars driving along the streets between them."""
    style = layout.style
    starts, ends, speeds, sizes, mats, wraps = [], [], [], [], [], []
    for _ in range(pedestrians if blocks else 0):
        i, j = blocks[int(rng.integers(len(blocks)))]
        x0, y0, x1, y1 = layout.block_rect(i, j)
        inset = rng.uniform(0.8, style.sidewalk_m - 0.5)
        ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) + inset * np.array(
            [[1, 1], [-1, 1], [-1, -1], [1, -1]]
        )
        side = int(rng.integers(4))
        a, b = ring[side], ring[(side + 1) % 4]
        starts.append(a)
        ends.append(b)
        speeds.append(rng.uniform(0.9, 1.6))
        sizes.append([0.5, 0.6, rng.uniform(1.55, 1.9)])
        mats.append(Material.CLOTH)
        wraps.append(False)
    if blocks:
        ii = [b[0] for b in blocks] + [b[0] + 1 for b in blocks]
        jj = [b[1] for b in blocks] + [b[1] + 1 for b in blocks]
    for _ in range(vehicles if blocks else 0):
        direction = rng.choice([-1.0, 1.0])
        offset = style.lane_offset_m + rng.uniform(-0.3, 0.3)
        if rng.random() < 0.5:  # along a north-south street, right-hand traffic
            x = layout.xs[int(rng.choice(ii))] + direction * offset
            a, b = np.array([x, layout.ys[0]]), np.array([x, layout.ys[-1]])
        else:
            y = layout.ys[int(rng.choice(jj))] - direction * offset
            a, b = np.array([layout.xs[0], y]), np.array([layout.xs[-1], y])
        if direction < 0:
            a, b = b, a
        starts.append(a)
        ends.append(b)
        speeds.append(rng.uniform(6.0, 12.0))
        sizes.append([rng.uniform(4.0, 4.8), 1.8, rng.uniform(1.4, 1.6)])
        mats.append(Material.CAR_PAINT)
        wraps.append(True)
    count = len(starts)
    starts, ends = np.array(starts).reshape(-1, 2), np.array(ends).reshape(-1, 2)
    lengths = np.linalg.norm(ends - starts, axis=1)
    return AgentBoxes(
        paths=[np.stack([a, b]) for a, b in zip(starts, ends, strict=True)],
        # Pedestrians walk on the sidewalk, a curb higher than the road.
        lift=np.array([CURB_HEIGHT_M if m == Material.CLOTH else 0.0 for m in mats]).reshape(-1),
        speed=np.array(speeds),
        phase=rng.uniform(0.0, 1.0, count) * 2.0 * lengths,
        size=np.array(sizes).reshape(-1, 3),
        material=np.array(mats, dtype=np.int64),
        wrap=np.array(wraps, dtype=bool),
        terrain=layout.terrain,
    )
