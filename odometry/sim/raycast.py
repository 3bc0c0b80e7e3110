"""Ray casting a sweep against a world: embree for the static mesh, exact boxes for moving agents.

`render_sweep` turns a sensor, the sensor poses of each column and a world into what a driver reports:
points in the sensor frame, intensity in the sensor's scale, per-point times and ring ids, with range
noise, calibration errors, lost returns and (unless ``deskewed``) the motion distortion of a moving sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from odometry.sim.agents import AgentBoxes
from odometry.sim.materials import (
    Material,
    detection_probability,
    native_intensity,
    penetration_depth,
    reflectance_signal,
    transmission,
)
from odometry.sim.sensors import SimSensor
from odometry.sim.world import World

#: Fraction of returns lost for no visible reason (electronics, multi-path, the rain drop on the window).
RANDOM_LOSS = 0.01


class WorldScene:
    """A world prepared for ray casting (the embree BVH is built once)."""

    def __init__(self, world: World):
        self.world = world
        self.materials = world.materials
        self.normals = world.normals()
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=np.ascontiguousarray(world.triangles, dtype=np.float32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each ray: (distance, triangle id), inf and -1 where the ray escapes."""
        result = self._scene.run(
            np.ascontiguousarray(origins, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        hit = result["geomID"] >= 0
        distance = np.where(hit, result["tfar"].astype(np.float64), np.inf)
        return distance, np.where(hit, result["primID"], -1)


@dataclass
class Sweep:
    """One rendered sweep, point order = firing order (column by column, top beam first)."""

    points: np.ndarray
    intensity: np.ndarray
    times: np.ndarray
    ring: np.ndarray
    materials: np.ndarray
    ranges: np.ndarray


def render_sweep(
    scene: WorldScene,
    sensor: SimSensor,
    column_poses: np.ndarray,
    reference_pose: np.ndarray,
    rng: np.random.Generator,
    deskewed: bool = False,
    agents: AgentBoxes | None = None,
    sweep_start: float = 0.0,
    dropouts: bool = True,
) -> Sweep:
    """Simulate one sweep.

    Args:
        column_poses: (C, 4, 4) world pose of the sensor when each column fires.
        reference_pose: the pose the scan is expressed in when ``deskewed`` (the sweep end).
        deskewed: express every point in ``reference_pose`` (a perfectly motion-compensated scan); else each
            point is in the sensor frame of its own firing time, as a real driver reports it.
        agents: moving boxes (pedestrians, cars) at the sweep's times.
        sweep_start: world time of column 0 (to place the agents).
        dropouts: lose weak returns and a random `RANDOM_LOSS` share (off only to test beam layouts).
    """
    profile = sensor.profile
    beams, columns = sensor.beams, sensor.columns
    # Column-major ray order = firing order.
    true_dirs = sensor.directions(true_beams=True).transpose(1, 0, 2)  # (C, B, 3)
    column_dirs = true_dirs @ np.swapaxes(column_poses[:, :3, :3], 1, 2)  # (C, B, 3) in the world
    world_dirs = column_dirs.reshape(-1, 3)
    origins = np.repeat(column_poses[:, :3, 3], beams, axis=0)
    column_time = np.repeat(sensor.column_times(), beams)
    ring = np.tile(np.arange(beams, dtype=np.int16), columns)

    distance, tri = scene.cast(origins, world_dirs)
    materials = np.where(tri >= 0, scene.materials[np.maximum(tri, 0)], 0).astype(np.int64)
    normals = scene.normals[np.maximum(tri, 0)]
    if agents is not None and len(agents):
        a_dist, a_normal, a_mat = agents.intersect(
            column_poses[:, :3, 3], column_dirs, sweep_start + sensor.column_times()
        )
        nearer = a_dist < distance
        distance = np.where(nearer, a_dist, distance)
        normals = np.where(nearer[:, None], a_normal, normals)
        materials = np.where(nearer, a_mat, materials)

    hit = np.isfinite(distance)
    cos_inc = np.abs(np.einsum("ij,ij->i", normals, world_dirs))
    distance, materials, cos_inc = _through_glass(distance, materials, cos_inc, hit, rng)
    distance, cos_inc = _into_canopy(distance, materials, cos_inc, hit, rng)

    measured = (
        distance + rng.normal(0.0, sensor.range_noise_m, len(distance)) + np.tile(sensor.range_offsets_m, columns)
    )
    keep = hit & np.isfinite(distance)
    keep &= (measured >= profile.min_range) & (measured <= sensor.max_return_m)
    if dropouts:
        safe_dist = np.where(keep, distance, 1.0)
        keep &= rng.random(len(keep)) < detection_probability(materials, cos_inc, safe_dist)
        keep &= rng.random(len(keep)) >= RANDOM_LOSS

    index = np.flatnonzero(keep)
    mats, cos_k, rng_k = materials[index], cos_inc[index], measured[index]
    # The driver places the point along the nominal beam, not where the light really went.
    nominal = sensor.directions(true_beams=False).transpose(1, 0, 2).reshape(-1, 3)[index]
    points = nominal * rng_k[:, None]
    if deskewed:
        column = index // beams
        to_ref = np.linalg.inv(reference_pose) @ column_poses  # (C, 4, 4)
        points = np.einsum("nij,nj->ni", to_ref[column, :3, :3], points) + to_ref[column, :3, 3]
    signal = reflectance_signal(mats, cos_k, rng_k, rng)
    intensity = native_intensity(profile, signal, mats, cos_k, rng_k, rng)
    return Sweep(points, intensity, column_time[index], ring[index], mats.astype(np.uint8), rng_k)


def _through_glass(distance, materials, cos_inc, hit, rng: np.random.Generator):
    """Rays that pass a window: half return from the room behind (furniture, walls), half are lost."""
    through = hit & (rng.random(len(distance)) < transmission(materials))
    if not through.any():
        return distance, materials, cos_inc
    distance = distance.copy()
    materials = materials.copy()
    cos_inc = cos_inc.copy()
    room = through & (rng.random(len(distance)) < 0.5)
    lost = through & ~room
    distance[room] += 0.3 + rng.exponential(2.0, int(room.sum()))
    materials[room] = Material.CONCRETE
    cos_inc[room] = rng.uniform(0.2, 1.0, int(room.sum()))
    distance[lost] = np.inf
    return distance, materials, cos_inc


#: A return from inside foliage comes from at most this many mean free paths behind its envelope (the far
#: side of a hedge; deeper in a crown the beam has most likely left it or been spent).
CANOPY_MAX_DEPTHS = 3.0


def _into_canopy(distance, materials, cos_inc, hit, rng: np.random.Generator):
    """Rays that hit turbid foliage return from a leaf an exponential depth inside it, drawn per shot, facing
    any way (see `Reflectance.depth_m`). Nothing is drawn where a sweep sees no such material."""
    depth = np.where(hit, penetration_depth(materials), 0.0)
    inside = np.flatnonzero(depth > 0.0)
    if not len(inside):
        return distance, cos_inc
    distance = distance.copy()
    cos_inc = cos_inc.copy()
    mean = depth[inside]
    distance[inside] += np.minimum(rng.exponential(1.0, len(inside)), CANOPY_MAX_DEPTHS) * mean
    cos_inc[inside] = rng.uniform(0.2, 1.0, len(inside))
    return distance, cos_inc
