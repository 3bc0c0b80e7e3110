"""Buildings: walls, windows, cornices and setback storeys; on streets, facades that are not one plane.

The town's buildings are boxes with glass panes just in front of their walls. A real facade is rarely
flat to a LiDAR: window reveals are 15-30 cm deep, balconies stand out a metre, bays and downpipes break
the wall. Every such step is a surface across the street's direction, which is what lets a scan be placed
along the street. ``building(..., relief=True)`` builds them from boxes (window reveals between piers and
floor bands, balconies, bay windows, pitched roofs on low houses), so a building costs a few hundred
triangles per facade."""

from __future__ import annotations

import numpy as np

from odometry.sim.materials import Material
from odometry.sim.world import CURB_HEIGHT_M, MeshBuilder, boxes, quads


class _Boxes:
    """Boxes collected per material and added to the mesh in one vectorised call each."""

    def __init__(self) -> None:
        self.parts: dict[Material, list[tuple]] = {}

    def add(self, material: Material, centres, z0, sizes, yaw: float) -> None:
        """K boxes: centres (K, 2), bottoms z0 (K,) or scalar, sizes (K, 3) or (3,)."""
        centres = np.atleast_2d(np.asarray(centres, dtype=np.float64))
        count = len(centres)
        z0 = np.broadcast_to(np.asarray(z0, dtype=np.float64), (count,))
        sizes = np.broadcast_to(np.asarray(sizes, dtype=np.float64), (count, 3))
        self.parts.setdefault(material, []).append((centres, z0, sizes, np.full(count, yaw)))

    def flush(self, mesh: MeshBuilder) -> None:
        for material, items in self.parts.items():
            centres, z0, sizes, yaws = (np.concatenate(column) for column in zip(*items, strict=True))
            mesh.add(boxes(centres, z0, sizes, yaws), material)


class _Wall:
    """One wall of a footprint: its start corner, unit direction along it, outward normal and length."""

    def __init__(self, start, along, normal, length: float, reveal: float, parts: _Boxes) -> None:
        self.start, self.along, self.normal = np.asarray(start), np.asarray(along), np.asarray(normal)
        self.length, self.reveal, self.parts = float(length), reveal, parts
        self.yaw = float(np.arctan2(along[1], along[0]))

    def point(self, a, out: float) -> np.ndarray:
        """Points ``a`` metres along the wall, ``out`` metres beyond the core's face."""
        a = np.asarray(a, dtype=np.float64)
        return self.start + a[..., None] * self.along + (out - self.reveal) * self.normal

    def box(self, material: Material, a0, a1, z0: float, z1: float, out0: float, out1: float) -> None:
        """Boxes from ``a0`` to ``a1`` (scalars or arrays) along the wall, ``z0`` to ``z1`` high and ``out0``
        to ``out1`` beyond the core's face."""
        a0, a1 = np.atleast_1d(np.asarray(a0, dtype=np.float64)), np.atleast_1d(np.asarray(a1, dtype=np.float64))
        middle = self.point(0.5 * (a0 + a1), 0.5 * (out0 + out1))
        sizes = np.column_stack([a1 - a0, np.full(len(a0), out1 - out0), np.full(len(a0), z1 - z0)])
        self.parts.add(material, middle, z0, sizes, self.yaw)


def _walls(rect: np.ndarray, reveal: float, parts: _Boxes) -> list[_Wall]:
    x0, y0, x1, y1 = rect
    return [
        _Wall((x0, y0), (1.0, 0.0), (0.0, -1.0), x1 - x0, reveal, parts),
        _Wall((x1, y1), (-1.0, 0.0), (0.0, 1.0), x1 - x0, reveal, parts),
        _Wall((x1, y0), (0.0, 1.0), (1.0, 0.0), y1 - y0, reveal, parts),
        _Wall((x0, y1), (0.0, -1.0), (-1.0, 0.0), y1 - y0, reveal, parts),
    ]


def building(
    mesh: MeshBuilder,
    rect: np.ndarray,
    corner_z: np.ndarray,
    rng: np.random.Generator,
    floors: int,
    fh: float,
    relief: bool = False,
) -> None:
    """A building on footprint ``rect`` (x0, y0, x1, y1) whose corners stand on the ground heights
    ``corner_z`` (4,): walls, windows, optional setback storeys and cornice. ``relief``: walls with window
    reveals, balconies and bays (`relief_building`), and a pitched roof on most low houses."""
    x0, y0, x1, y1 = rect
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    base = float(corner_z.min()) - 0.3  # sink into the slope instead of floating over it
    top = float(corner_z.max()) + CURB_HEIGHT_M + floors * fh
    facade = Material.BRICK if rng.random() < 0.4 else Material.CONCRETE
    ground = float(corner_z.mean()) + CURB_HEIGHT_M
    if relief:
        relief_building(mesh, rect, base, top, ground, floors, fh, facade, rng)
        if floors <= 2 and rng.random() < 0.7:
            gable_roof(mesh, rect, top, rng.uniform(2.0, 4.0), Material.BRICK)
            return
    else:
        mesh.add(boxes([[cx, cy]], base, [[x1 - x0, y1 - y0, top - base]]), facade)
    if rng.random() < 0.6:  # cornice: a ledge around the roof
        mesh.add(boxes([[cx, cy]], top - 0.6, [[x1 - x0 + 0.6, y1 - y0 + 0.6, 0.6]]), Material.CONCRETE)
    if floors >= 3 and rng.random() < 0.35:  # setback storeys
        inset = rng.uniform(1.5, 3.5)
        extra = int(rng.integers(1, 4))
        size = [x1 - x0 - 2 * inset, y1 - y0 - 2 * inset, extra * fh]
        if min(size[:2]) > 4.0:
            mesh.add(boxes([[cx, cy]], top, [size]), facade)
    if not relief:
        mesh.add(_windows(rect, ground, floors, fh, rng), Material.GLASS)


def _windows(rect: np.ndarray, ground: float, floors: int, fh: float, rng: np.random.Generator) -> np.ndarray:
    """Glass panes 3 cm in front of each facade: one per 3 m bay and floor, a shop front at street level."""
    x0, y0, x1, y1 = rect
    width = rng.uniform(1.1, 1.8)
    height = rng.uniform(1.2, 1.8)
    shop = rng.random() < 0.5
    out = []
    # Each facade: start corner, unit direction along it, outward normal, length.
    for start, along, normal, length in (
        ((x0, y0), (1.0, 0.0), (0.0, -1.0), x1 - x0),
        ((x1, y1), (-1.0, 0.0), (0.0, 1.0), x1 - x0),
        ((x1, y0), (0.0, 1.0), (1.0, 0.0), y1 - y0),
        ((x0, y1), (0.0, -1.0), (-1.0, 0.0), y1 - y0),
    ):
        bays = int((length - 2.0) // 3.0)
        if bays < 1:
            continue
        offsets = 1.0 + (length - 2.0) * (np.arange(bays) + 0.5) / bays
        first = 1 if shop else 0
        levels = np.arange(first, floors)
        s, z = np.meshgrid(offsets, levels, indexing="ij")
        s, z = s.ravel(), z.ravel()
        half = np.full_like(s, width / 2)
        bottom = ground + z * fh + 0.9
        top = bottom + height
        if shop:
            s = np.concatenate([s, offsets])
            half = np.concatenate([half, np.full(bays, min(1.4, (length - 2.0) / bays / 2 - 0.1))])
            bottom = np.concatenate([bottom, np.full(bays, ground + 0.3)])
            top = np.concatenate([top, np.full(bays, ground + 2.6)])
        along_v, normal_v = np.array(along), np.array(normal)
        base = np.array(start) + 0.03 * normal_v
        left = base + (s - half)[:, None] * along_v
        right = base + (s + half)[:, None] * along_v
        corners = np.stack(
            [
                np.column_stack([left, bottom]),
                np.column_stack([right, bottom]),
                np.column_stack([right, top]),
                np.column_stack([left, top]),
            ],
            axis=1,
        )
        out.append(quads(corners))
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def relief_building(
    mesh: MeshBuilder,
    rect: np.ndarray,
    base: float,
    top: float,
    ground: float,
    floors: int,
    fh: float,
    material: Material,
    rng: np.random.Generator,
) -> None:
    """Walls of a building on ``rect`` (x0, y0, x1, y1) from ``base`` to ``top``: a core set back by the
    window reveal, and on each facade the floor bands and piers that frame its windows."""
    x0, y0, x1, y1 = rect
    reveal = rng.uniform(0.15, 0.3)
    parts = _Boxes()
    centre = [(x0 + x1) / 2, (y0 + y1) / 2]
    parts.add(material, centre, base, [x1 - x0 - 2 * reveal, y1 - y0 - 2 * reveal, top - base], 0.0)
    bay = rng.uniform(2.6, 3.8)
    window_w = bay * rng.uniform(0.4, 0.65)
    window_h = rng.uniform(1.2, 1.8)
    shop = rng.random() < 0.4
    balconies = floors >= 3 and rng.random() < 0.35
    bay_window = floors >= 3 and rng.random() < 0.2
    glass = []
    for wall in _walls(rect, reveal, parts):
        count = max(int((wall.length - 1.0) // bay), 0)
        if count == 0:  # a narrow wall: plain
            wall.box(material, 0.0, wall.length, base, top, 0.0, reveal)
            continue
        offsets = (wall.length - count * bay) / 2 + bay * (np.arange(count) + 0.5)
        levels = []  # (bottom, top, half width) of the openings of each storey
        for floor in range(floors):
            if floor == 0 and shop:
                levels.append((ground + 0.3, ground + 2.7, min(bay / 2 - 0.25, 1.6)))
            else:
                sill = ground + floor * fh + 0.9
                levels.append((sill, sill + window_h, window_w / 2))
        edges = [base] + [z for bottom, upper, _ in levels for z in (bottom, upper)] + [top]
        for z0, z1 in zip(edges[::2], edges[1::2], strict=True):  # floor bands: the whole length
            if z1 > z0:
                wall.box(material, 0.0, wall.length, z0, z1, 0.0, reveal)
        for bottom, upper, half in levels:  # piers between the openings, glass at the back of each
            cuts = np.concatenate([[0.0], np.column_stack([offsets - half, offsets + half]).ravel(), [wall.length]])
            wall.box(material, cuts[::2], cuts[1::2], bottom, upper, 0.0, reveal)
            left, right = wall.point(offsets - half, 0.01), wall.point(offsets + half, 0.01)
            low, high = np.full(count, bottom), np.full(count, upper)
            corners = [np.column_stack(c) for c in ((left, low), (right, low), (right, high), (left, high))]
            glass.append(np.stack(corners, axis=1))
        if balconies:
            chosen = offsets[rng.random(count) < 0.5]
            a0, a1 = chosen - window_w / 2 - 0.5, chosen + window_w / 2 + 0.5
            for floor in range(1, floors):
                z = ground + floor * fh
                wall.box(Material.CONCRETE, a0, a1, z, z + 0.15, reveal, reveal + 1.2)
                wall.box(Material.METAL, a0, a1, z + 0.15, z + 1.1, reveal + 1.15, reveal + 1.2)
        if bay_window and count >= 3:
            k = int(rng.integers(0, count))
            a0, a1 = offsets[k] - bay / 2 + 0.2, offsets[k] + bay / 2 - 0.2
            wall.box(material, a0, a1, ground + fh, ground + (floors - 1) * fh, reveal, reveal + 0.7)
    parts.flush(mesh)
    if glass:
        mesh.add(quads(np.concatenate(glass)), Material.GLASS)


def gable_roof(mesh: MeshBuilder, rect: np.ndarray, eave: float, rise: float, material: Material) -> None:
    """A pitched roof over ``rect`` with its ridge along the longer side, overhanging 0.4 m."""
    x0, y0, x1, y1 = np.asarray(rect, dtype=np.float64) + np.array([-0.4, -0.4, 0.4, 0.4])
    along_y = x1 - x0 < y1 - y0
    if along_y:  # build with the ridge along x, then swap the axes back
        x0, y0, x1, y1 = y0, x0, y1, x1
    mid, ridge = (y0 + y1) / 2, eave + rise
    slopes = quads(
        np.array(
            [
                [[x0, y0, eave], [x1, y0, eave], [x1, mid, ridge], [x0, mid, ridge]],
                [[x1, y1, eave], [x0, y1, eave], [x0, mid, ridge], [x1, mid, ridge]],
            ]
        )
    )
    gables = np.array(
        [[[x0, y0, eave], [x0, mid, ridge], [x0, y1, eave]], [[x1, y1, eave], [x1, mid, ridge], [x1, y0, eave]]]
    )
    triangles = np.concatenate([slopes, gables])
    mesh.add(triangles[..., [1, 0, 2]] if along_y else triangles, material)
