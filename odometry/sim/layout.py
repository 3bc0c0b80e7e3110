"""The plan of a procedural town: terrain, the street grid, and which blocks hold what.

Everything here is a pure function of the seed and cheap to compute, so scenarios can plan routes over the
whole town while `world` only builds the meshes of the blocks near the route. Each block draws its own
random numbers from ``(seed, i, j)``: a block looks the same whichever other blocks are built.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np


@dataclass(frozen=True)
class TownStyle:
    """What kind of place the generator draws. Defaults describe a dense European-style town.

    Attributes:
        lines_x / lines_y: number of north-south / east-west streets.
        block_size_m: range of distances between neighbouring streets.
        road_half_width_m: curb to centre line (two 3.5 m lanes plus a 2.2 m parking lane each side).
        sidewalk_m: sidewalk width between the curb and the block interior.
        lane_offset_m: distance of the driving line right of the centre line.
        floors: range of building floors.
        floor_height_m: storey height.
        block_kinds: relative weights of built-up, park and parking-lot blocks.
        tree_spacing_m: mean distance between street trees.
        tree_probability: chance that a street-tree slot holds a tree.
        car_probability: chance that a parking slot holds a car.
        terrain_amplitude_m: peak-to-mean height of the gentle terrain.
    """

    lines_x: int = 7
    lines_y: int = 6
    block_size_m: tuple[float, float] = (70.0, 120.0)
    road_half_width_m: float = 5.7
    sidewalk_m: float = 3.0
    lane_offset_m: float = 1.75
    floors: tuple[int, int] = (2, 7)
    floor_height_m: float = 3.2
    block_kinds: tuple[tuple[str, float], ...] = (("built", 0.8), ("park", 0.12), ("parking", 0.08))
    tree_spacing_m: float = 11.0
    tree_probability: float = 0.65
    car_probability: float = 0.55
    terrain_amplitude_m: float = 1.5


TOWN = TownStyle()
#: A campus: wide blocks, low buildings standing back from the street, lawns and many trees.
CAMPUS = TownStyle(
    lines_x=6,
    lines_y=5,
    block_size_m=(90.0, 150.0),
    floors=(1, 4),
    block_kinds=(("built", 0.6), ("park", 0.3), ("parking", 0.1)),
    tree_spacing_m=9.0,
    tree_probability=0.85,
    car_probability=0.45,
)


class BlockKind(Enum):
    BUILT = "built"
    PARK = "park"
    PARKING = "parking"


@dataclass(frozen=True)
class Terrain:
    """Gentle rolling terrain: a sum of long-wavelength sinusoids (slopes stay below ~3 %)."""

    amplitudes: np.ndarray
    wavevectors: np.ndarray  # (K, 2) rad/m
    phases: np.ndarray

    @classmethod
    def from_seed(cls, seed: int, amplitude_m: float) -> Terrain:
        rng = np.random.default_rng([seed, 7919])
        count = 4
        wavelengths = rng.uniform(180.0, 450.0, count)
        angles = rng.uniform(0.0, np.pi, count)
        wavevectors = (2.0 * np.pi / wavelengths)[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
        amplitudes = rng.dirichlet(np.ones(count)) * amplitude_m
        return cls(amplitudes, wavevectors, rng.uniform(0.0, 2.0 * np.pi, count))

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        arg = np.multiply.outer(np.asarray(x, dtype=np.float64), self.wavevectors[:, 0])
        arg += np.multiply.outer(np.asarray(y, dtype=np.float64), self.wavevectors[:, 1])
        return np.sin(arg + self.phases) @ self.amplitudes

    def gradient(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(..., 2) dz/dx, dz/dy."""
        arg = np.multiply.outer(np.asarray(x, dtype=np.float64), self.wavevectors[:, 0])
        arg += np.multiply.outer(np.asarray(y, dtype=np.float64), self.wavevectors[:, 1])
        weights = np.cos(arg + self.phases) * self.amplitudes
        return np.stack([weights @ self.wavevectors[:, 0], weights @ self.wavevectors[:, 1]], axis=-1)


@dataclass(frozen=True)
class TownLayout:
    """Street grid of one town. Street ``i`` runs north-south at ``xs[i]``, street ``j`` east-west at ``ys[j]``."""

    seed: int
    style: TownStyle
    xs: np.ndarray
    ys: np.ndarray
    terrain: Terrain

    @classmethod
    def from_seed(cls, seed: int, style: TownStyle = TOWN) -> TownLayout:
        rng = np.random.default_rng([seed, 104729])
        xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*style.block_size_m, style.lines_x - 1))])
        ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*style.block_size_m, style.lines_y - 1))])
        # Centre the town on the origin: float32 ray casting keeps millimetre precision near it.
        return cls(seed, style, xs - xs.mean(), ys - ys.mean(), Terrain.from_seed(seed, style.terrain_amplitude_m))

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.xs), len(self.ys)

    def node(self, i: int, j: int) -> np.ndarray:
        return np.array([self.xs[i], self.ys[j]])

    def block_rect(self, i: int, j: int) -> tuple[float, float, float, float]:
        """Curb rectangle (x0, y0, x1, y1) of block (i, j), between streets i, i+1 and j, j+1."""
        hw = self.style.road_half_width_m
        return self.xs[i] + hw, self.ys[j] + hw, self.xs[i + 1] - hw, self.ys[j + 1] - hw

    def block_rng(self, i: int, j: int, purpose: int = 0) -> np.random.Generator:
        return np.random.default_rng([self.seed, i, j, purpose])

    def block_kind(self, i: int, j: int) -> BlockKind:
        names = [name for name, _ in self.style.block_kinds]
        weights = np.array([weight for _, weight in self.style.block_kinds])
        pick = self.block_rng(i, j, 1).choice(len(names), p=weights / weights.sum())
        return BlockKind(names[pick])

    def blocks_near(self, xy: np.ndarray, radius_m: float) -> list[tuple[int, int]]:
        """Blocks whose curb rectangle comes within ``radius_m`` of any of the (N, 2) points."""
        out = []
        for i in range(len(self.xs) - 1):
            for j in range(len(self.ys) - 1):
                x0, y0, x1, y1 = self.block_rect(i, j)
                dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0.0)
                dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0.0)
                if np.min(np.hypot(dx, dy)) <= radius_m:
                    out.append((i, j))
        return out
