"""The procedural town's blocks: slab, curbs and sidewalk, then buildings, a park or a parking lot, then
the street furniture along the curbs, and the paint of the streets between the junctions."""

from __future__ import annotations

import numpy as np

from odometry.sim.buildings import building
from odometry.sim.layout import BlockKind, Terrain, TownLayout
from odometry.sim.materials import Material
from odometry.sim.world import (
    CURB_HEIGHT_M,
    PAINT_LIFT_M,
    MeshBuilder,
    World,
    WorldVariant,
    boxes,
    cars,
    fence,
    flat_rects,
    heightfield,
    signs,
    street_lights,
    trees,
    vertical_strip,
)


def _footprints_overlap(rect: np.ndarray, others: list[np.ndarray], clearance: float) -> bool:
    return any(
        rect[0] < o[2] + clearance and o[0] < rect[2] + clearance and rect[1] < o[3] + clearance and o[1] < rect[3]
        for o in others
    )


def rect_corner_heights(rect: np.ndarray, terrain: Terrain) -> np.ndarray:
    x0, y0, x1, y1 = rect
    return terrain.height(np.array([x0, x1, x1, x0]), np.array([y0, y0, y1, y1]))


def block(mesh: MeshBuilder, layout: TownLayout, i: int, j: int, variant: WorldVariant) -> None:
    """Slab with curbs and sidewalk, then the contents of its kind, then the street furniture."""
    style, terrain = layout.style, layout.terrain
    x0, y0, x1, y1 = layout.block_rect(i, j)
    sw = style.sidewalk_m
    kind = layout.block_kind(i, j)
    rng = layout.block_rng(i, j, 2)
    for rect in (
        (x0, y0, x1, y0 + sw),
        (x0, y1 - sw, x1, y1),
        (x0, y0 + sw, x0 + sw, y1 - sw),
        (x1 - sw, y0 + sw, x1, y1 - sw),
    ):
        mesh.add(heightfield(*rect, terrain, CURB_HEIGHT_M), Material.CONCRETE)
    inner = (x0 + sw, y0 + sw, x1 - sw, y1 - sw)
    interior = Material.ASPHALT if kind == BlockKind.PARKING else Material.GRASS
    mesh.add(heightfield(*inner, terrain, CURB_HEIGHT_M), interior)
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        mesh.add(vertical_strip(a, b, terrain, CURB_HEIGHT_M), Material.CONCRETE)

    if kind == BlockKind.BUILT:
        _built_interior(mesh, layout, np.array(inner), rng)
    elif kind == BlockKind.PARK:
        _park_interior(mesh, layout, np.array(inner), rng, variant)
    else:
        _parking_interior(mesh, layout, np.array(inner), layout.block_rng(i, j, 5), i, j, variant)
    _street_furniture(mesh, layout, i, j, variant)


def _built_interior(mesh: MeshBuilder, layout: TownLayout, inner: np.ndarray, rng: np.random.Generator) -> None:
    style, terrain = layout.style, layout.terrain
    x0, y0, x1, y1 = inner
    placed: list[np.ndarray] = []
    max_depth = min(x1 - x0, y1 - y0) / 2 - 1.0
    # (axis along the facade, which end is the street side)
    for side in ("south", "north", "west", "east"):
        along0, along1 = (x0, x1) if side in ("south", "north") else (y0, y1)
        cursor = along0 + rng.uniform(0.0, 4.0)
        while cursor < along1 - 8.0:
            width = min(rng.uniform(10.0, 28.0), along1 - cursor)
            if rng.random() < 0.12:  # an alley or a gap between houses
                cursor += rng.uniform(3.0, 9.0)
                continue
            setback = rng.uniform(0.3, 1.0) if rng.random() < 0.7 else rng.uniform(2.0, 5.0)
            depth = min(rng.uniform(12.0, 24.0), max_depth - setback)
            if depth < 6.0:
                break
            rect = _side_rect(side, cursor, cursor + width, setback, depth, inner)
            if not _footprints_overlap(rect, placed, 0.5):
                placed.append(rect)
                floors = int(rng.integers(style.floors[0], style.floors[1] + 1))
                building(mesh, rect, rect_corner_heights(rect, terrain), rng, floors, style.floor_height_m)
            cursor += width + (rng.uniform(0.0, 1.5) if rng.random() < 0.5 else 0.0)
    # Trees and hedges in the courtyards behind.
    count = int(rng.integers(2, 7))
    xy = rng.uniform([x0 + 12, y0 + 12], [max(x1 - 12, x0 + 13), max(y1 - 12, y0 + 13)], (count, 2))
    keep = [k for k in range(count) if not _footprints_overlap(np.r_[xy[k] - 2, xy[k] + 2], placed, 0.0)]
    xy = xy[keep]
    trees(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, rng, 1.0)


def _side_rect(side: str, a0: float, a1: float, setback: float, depth: float, inner: np.ndarray) -> np.ndarray:
    x0, y0, x1, y1 = inner
    if side == "south":
        return np.array([a0, y0 + setback, a1, y0 + setback + depth])
    if side == "north":
        return np.array([a0, y1 - setback - depth, a1, y1 - setback])
    if side == "west":
        return np.array([x0 + setback, a0, x0 + setback + depth, a1])
    return np.array([x1 - setback - depth, a0, x1 - setback, a1])


def _park_interior(mesh: MeshBuilder, layout: TownLayout, inner, rng: np.random.Generator, variant: WorldVariant):
    terrain = layout.terrain
    x0, y0, x1, y1 = inner
    area = (x1 - x0) * (y1 - y0)
    count = int(area / 180.0)
    xy = rng.uniform([x0 + 3, y0 + 3], [x1 - 3, y1 - 3], (count, 2))
    trees(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, rng, variant.foliage)
    ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]) + np.array(
        [[0.4, 0.4], [-0.4, 0.4], [-0.4, -0.4], [0.4, -0.4], [0.4, 0.4]]
    )
    for a, b in zip(ring[:-1], ring[1:], strict=True):
        # Leave a gate in the middle of each side.
        mid = (a + b) / 2
        direction = (b - a) / np.linalg.norm(b - a)
        fence(mesh, a, mid - 2.0 * direction, terrain, CURB_HEIGHT_M)
        fence(mesh, mid + 2.0 * direction, b, terrain, CURB_HEIGHT_M)
    benches = rng.uniform([x0 + 5, y0 + 5], [x1 - 5, y1 - 5], (int(rng.integers(3, 8)), 2))
    mesh.add(
        boxes(
            benches,
            terrain.height(benches[:, 0], benches[:, 1]) + CURB_HEIGHT_M,
            [1.8, 0.6, 0.8],
            rng.uniform(0, np.pi, len(benches)),
        ),
        Material.METAL,
    )


def _parking_interior(mesh, layout: TownLayout, inner, rng: np.random.Generator, i: int, j: int, variant: WorldVariant):
    terrain = layout.terrain
    x0, y0, x1, y1 = inner
    rows = np.arange(y0 + 6.0, y1 - 5.0, 15.0)
    slots = np.arange(x0 + 3.0, x1 - 3.0, 2.7)
    sx, sy = np.meshgrid(slots, np.concatenate([rows, rows + 5.2]), indexing="ij")
    sx, sy = sx.ravel(), sy.ravel()
    lines = np.column_stack([sx - 1.35 - 0.06, sy - 2.5, sx - 1.35 + 0.06, sy + 2.5])
    mesh.add(flat_rects(lines, terrain, CURB_HEIGHT_M + PAINT_LIFT_M), Material.PAINT)
    occupied = np.random.default_rng([layout.seed, i, j, 6, variant.parking_seed]).random(len(sx)) < 0.6
    xy = np.column_stack([sx, sy])[occupied]
    cars(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, np.full(len(xy), np.pi / 2), rng)
    lamps = np.column_stack([np.full(len(rows), (x0 + x1) / 2), rows + 10.0])
    lamps = lamps[lamps[:, 1] < y1 - 2]
    street_lights(
        mesh, lamps, terrain.height(lamps[:, 0], lamps[:, 1]) + CURB_HEIGHT_M, np.tile([[1.0, 0.0]], (len(lamps), 1))
    )


def _street_furniture(mesh: MeshBuilder, layout: TownLayout, i: int, j: int, variant: WorldVariant) -> None:
    """Along each of the block's four curbs: trees, lamp posts, signs at the corners, parked cars."""
    style, terrain = layout.style, layout.terrain
    x0, y0, x1, y1 = layout.block_rect(i, j)
    rng = layout.block_rng(i, j, 3)
    parking = np.random.default_rng([layout.seed, i, j, 4, variant.parking_seed])
    center = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    # Curbs as (start, end) going counter-clockwise, so the road lies to the right of travel.
    curbs = [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))]
    for a, b in curbs:
        a, b = np.array(a), np.array(b)
        length = float(np.linalg.norm(b - a))
        along = (b - a) / length
        outward = np.array([along[1], -along[0]])  # toward the road
        if np.dot(outward, (a + b) / 2 - center) < 0:
            outward = -outward
        # Street trees 0.9 m behind the curb.
        slots = np.arange(8.0, length - 8.0, style.tree_spacing_m) + rng.uniform(-1.5, 1.5)
        slots = slots[(rng.random(len(slots)) < style.tree_probability) & (slots > 6) & (slots < length - 6)]
        xy = a + slots[:, None] * along - 0.9 * outward
        trees(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, rng, variant.foliage)
        # Lamp posts 0.4 m behind the curb, every ~27 m, between the trees.
        lamps = np.arange(rng.uniform(10.0, 20.0), length - 6.0, 27.0)
        xy = a + lamps[:, None] * along - 0.4 * outward
        street_lights(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, np.tile(outward, (len(xy), 1)))
        # A sign near the start corner, facing the traffic that drives toward that corner (right-hand traffic).
        if rng.random() < 0.8:
            xy = (a + 3.5 * along - 0.5 * outward)[None]
            signs(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, along[None], rng)
        # Bollards and bins.
        clutter = rng.uniform(6.0, length - 6.0, int(rng.integers(1, 5)))
        xy = a + clutter[:, None] * along - rng.uniform(1.5, 2.5, len(clutter))[:, None] * outward
        mesh.add(boxes(xy, terrain.height(xy[:, 0], xy[:, 1]) + CURB_HEIGHT_M, [0.5, 0.5, 0.95]), Material.METAL)
        # Parked cars in the parking lane, 1.1 m out from the curb, away from the corners.
        slots = np.arange(12.0, length - 12.0, 6.0)
        slots = slots[parking.random(len(slots)) < style.car_probability] + parking.uniform(-0.6, 0.6)
        xy = a + slots[:, None] * along + 1.1 * outward
        yaw = np.full(len(xy), np.arctan2(along[1], along[0]) + (np.pi if parking.random() < 0.5 else 0.0))
        cars(mesh, xy, terrain.height(xy[:, 0], xy[:, 1]), yaw, parking)


def street_markings(mesh: MeshBuilder, layout: TownLayout, segments: list[tuple[tuple[int, int], tuple[int, int]]]):
    """Paint on each street segment between two neighbouring junctions: dashed centre line, solid lines
    between the driving and parking lanes, zebra crossings and stop lines at both ends."""
    hw = layout.style.road_half_width_m
    rects = []
    for (i0, j0), (i1, j1) in segments:
        p0, p1 = layout.node(i0, j0), layout.node(i1, j1)
        horizontal = j0 == j1
        a, b = (p0[0], p1[0]) if horizontal else (p0[1], p1[1])
        a, b = min(a, b), max(a, b)
        c = p0[1] if horizontal else p0[0]
        start, end = a + hw + 4.5, b - hw - 4.5
        if end - start < 6.0:
            continue
        along = []  # rectangles in (along0, across0, along1, across1)
        dashes = np.arange(start, end - 3.0, 9.0)
        along += [(d, c - 0.06, d + 3.0, c + 0.06) for d in dashes]
        along += [(start, c + side * 3.5 - 0.06, end, c + side * 3.5 + 0.06) for side in (-1, 1)]
        for edge, sign in ((a + hw, 1.0), (b - hw, -1.0)):
            zebra_lo, zebra_hi = sorted((edge + sign * 0.5, edge + sign * 3.5))
            across = np.arange(c - 3.25, c + 3.3, 1.0)
            along += [(zebra_lo, q - 0.25, zebra_hi, q + 0.25) for q in across]
            stop_lo, stop_hi = sorted((edge + sign * 4.0, edge + sign * 4.4))
            lane = (c - 3.5, c) if sign > 0 else (c, c + 3.5)  # right-hand traffic arrives on this lane
            along.append((stop_lo, lane[0], stop_hi, lane[1]))
        for r in along:
            rects.append(r if horizontal else (r[1], r[0], r[3], r[2]))
    if rects:
        rects = np.asarray(rects, dtype=np.float64)
        # Long lines follow the terrain in 6 m pieces.
        pieces = []
        for x0, y0, x1, y1 in rects:
            n = max(int(np.ceil(max(x1 - x0, y1 - y0) / 6.0)), 1)
            if x1 - x0 >= y1 - y0:
                cuts = np.linspace(x0, x1, n + 1)
                pieces += [(u, y0, v, y1) for u, v in zip(cuts[:-1], cuts[1:], strict=True)]
            else:
                cuts = np.linspace(y0, y1, n + 1)
                pieces += [(x0, u, x1, v) for u, v in zip(cuts[:-1], cuts[1:], strict=True)]
        mesh.add(flat_rects(np.asarray(pieces), layout.terrain, PAINT_LIFT_M), Material.PAINT)


def build_town(layout: TownLayout, blocks: list[tuple[int, int]], variant: WorldVariant = WorldVariant()) -> World:
    """The mesh of ``blocks`` of ``layout``: ground, blocks, and the paint of the streets around them."""
    mesh = MeshBuilder()
    hw = layout.style.road_half_width_m
    rects = np.array([layout.block_rect(i, j) for i, j in blocks])
    margin = hw + 30.0
    bounds = (
        rects[:, 0].min() - margin,
        rects[:, 1].min() - margin,
        rects[:, 2].max() + margin,
        rects[:, 3].max() + margin,
    )
    mesh.add(heightfield(*bounds, layout.terrain), Material.ASPHALT)
    segments = set()
    for i, j in blocks:
        block(mesh, layout, i, j, variant)
        segments |= {
            ((i, j), (i + 1, j)),
            ((i, j + 1), (i + 1, j + 1)),
            ((i, j), (i, j + 1)),
            ((i + 1, j), (i + 1, j + 1)),
        }
    street_markings(mesh, layout, sorted(segments))
    return mesh.build(layout.terrain, bounds)
