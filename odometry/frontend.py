"""The KISS-ICP front end: per-frame odometry that keeps intensity, and keyframe selection.

KISS-ICP deskews, range-crops and downsamples a scan internally and hands back xyz only, so the per-point
intensity MinkUNeXt-SI needs can no longer be matched to its output. The front end therefore deskews the
scan itself (`deskew_points`: KISS-ICP's model with its constant-velocity estimate ``last_delta``, to the END
of the scan, the convention since kiss-icp 1.2), range-filters points and intensity together, and registers
the already deskewed, already filtered scan with KISS-ICP's preprocessing switched off (it would have
nothing left to do), so index correspondence holds. Poses are ``T_world_sensor`` at the end of each sweep,
in the frame of the first registered scan.

A frame that cannot be registered (too few points in range: an empty or all-far scan, or a reader error
reported through `Frontend.skip`) is skipped with a `SkippedFrameWarning`; its pose is the constant-velocity
prediction and the run goes on.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field
from scipy.spatial.transform import Rotation

from odometry.base.config import YamlConfig
from odometry.base.geometry import point_ranges, relative, rotation_angle
from odometry.base.sensors import SensorProfile
from odometry.frame import Frame


class SkippedFrameWarning(UserWarning):
    """A frame could not be registered and was skipped; its pose is the constant-velocity prediction."""


def warn_skipped(index: int, reason: str) -> None:
    """Issue the `SkippedFrameWarning` of frame ``index`` (also where the front end ran in another process)."""
    warnings.warn(f"frame {index} skipped: {reason}", SkippedFrameWarning, stacklevel=3)


class FrontendConfig(YamlConfig):
    """KISS-ICP odometry and keyframe selection settings; every default is documented below."""

    kind = "front-end config"

    max_range: float | None = Field(
        None, gt=0, description="metres; points farther away are dropped. None: the sensor profile's max_range"
    )
    min_range: float | None = Field(
        None, ge=0, description="metres; points closer are dropped (ego vehicle). None: the sensor profile's min_range"
    )
    # KISS-ICP's own rule, max_range / 100, cost 1.7x the CPU time at the same ATE on 500 frames of sim:town.
    voxel_size: float | None = Field(
        None,
        gt=0,
        description="KISS-ICP map voxel (m); the scan is downsampled at 0.5x for the map and 1.5x for registration. "
        "None: max_range / 80, 1.5 m for an HDL-64E's 120 m",
    )
    # KISS-ICP's default is 20. Registration time is proportional to it; with convergence at 2e-3, 6 instead of 10
    # cost 30-37 % less time per frame (HDL-64E on sim:town and KITTI 00's route, VLP-16 on sim:campus, 600-800
    # frames each) at an ATE 20 % lower on the town, 5 % lower on the campus and 13 % higher on the route.
    max_points_per_voxel: int = Field(6, gt=0, description="KISS-ICP local-map points per voxel")
    # KISS-ICP's default is 1e-4; on its own, 2e-3 instead of 1e-3 cost 19 % less time per frame at +4 % ATE on the
    # first 800 frames of KITTI 00's route (1e-3 had cost 19 % less than 1e-4 on 420 frames of sim:town).
    convergence_criterion: float = Field(
        2e-3, gt=0, description="KISS-ICP stops iterating once an update is smaller than this"
    )
    deskew: bool = Field(True, description="motion-compensate scans that carry per-point times")
    max_threads: int = Field(
        1, ge=0, description="KISS-ICP registration threads; 1 keeps runs bit-reproducible (TBB sums are not), 0: all"
    )
    min_points: int = Field(100, ge=1, description="a scan with fewer points in range is skipped as unregistrable")
    keyframe_distance_m: float = Field(
        3.0, gt=0, description="a new keyframe once the travelled path since the last one reaches this (m)"
    )
    keyframe_rotation_deg: float = Field(
        20.0, gt=0, description="... or once the rotation since the last keyframe reaches this (degrees)"
    )

    def ranges(self, sensor: SensorProfile) -> tuple[float, float]:
        """(min_range, max_range) in metres for this sensor."""
        max_range = sensor.max_range if self.max_range is None else self.max_range
        min_range = sensor.min_range if self.min_range is None else self.min_range
        return min_range, max_range


@dataclass
class FrontendKeyframe:
    """A keyframe as the front end produces it (the loop closer downsamples it and adds its id, descriptor and
    optimised pose).

    Attributes:
        frame_index: index of the frame in the sequence.
        stamp: seconds.
        pose: (4, 4) odometry ``T_world_sensor`` at the end of the sweep.
        points: (N, 3) float64 deskewed, range-filtered scan in the sensor frame.
        intensity: (N,) float32 aligned with ``points`` (raw sensor scale), or None.
    """

    frame_index: int
    stamp: float
    pose: np.ndarray
    points: np.ndarray
    intensity: np.ndarray | None


@dataclass
class OdometryStep:
    """What the front end reports for one frame."""

    frame_index: int
    stamp: float
    pose: np.ndarray
    skipped: bool = False
    reason: str = ""
    keyframe: FrontendKeyframe | None = None


@dataclass
class KeyframeSelector:
    """Starts a keyframe when the path travelled or the rotation since the last keyframe reaches a threshold."""

    distance_m: float
    rotation_deg: float
    _last_pose: np.ndarray | None = None
    _previous_pose: np.ndarray | None = None
    _travelled: float = 0.0

    def update(self, pose: np.ndarray) -> bool:
        """Feed the pose of the next registered frame; True when that frame is a keyframe."""
        if self._last_pose is None:
            self._last_pose = self._previous_pose = pose
            return True
        self._travelled += float(np.linalg.norm(pose[:3, 3] - self._previous_pose[:3, 3]))
        self._previous_pose = pose
        turned = math.degrees(float(rotation_angle(relative(self._last_pose, pose))))
        if self._travelled >= self.distance_m or turned >= self.rotation_deg:
            self._last_pose, self._travelled = pose, 0.0
            return True
        return False


@dataclass
class Frontend:
    """KISS-ICP odometry over a stream of `Frame`s; call `register` per frame (or `skip` for a frame the
    reader could not produce)."""

    sensor: SensorProfile
    config: FrontendConfig = field(default_factory=FrontendConfig)

    def __post_init__(self) -> None:
        from kiss_icp.kiss_icp import KissICP

        self.min_range, self.max_range = self.config.ranges(self.sensor)
        self.odometry = KissICP(self._kiss_config())
        # Scans reach KISS-ICP already deskewed and range-filtered, so its own preprocessing would only copy them.
        self.odometry.preprocessor = _AlreadyPreprocessed()
        self.selector = KeyframeSelector(self.config.keyframe_distance_m, self.config.keyframe_rotation_deg)
        self.poses: list[np.ndarray] = []
        self.skipped: list[tuple[int, str]] = []
        self.keyframe_count = 0
        self._registered = 0

    def _kiss_config(self):
        from kiss_icp.config import load_config

        cfg = load_config(None)
        cfg.data.max_range = self.max_range
        cfg.data.min_range = self.min_range
        cfg.data.deskew = False  # done here, on xyz + intensity
        cfg.mapping.voxel_size = self.voxel_size
        cfg.mapping.max_points_per_voxel = self.config.max_points_per_voxel
        cfg.registration.max_num_threads = self.config.max_threads
        cfg.registration.convergence_criterion = self.config.convergence_criterion
        return cfg

    @property
    def voxel_size(self) -> float:
        return self.max_range / 80.0 if self.config.voxel_size is None else self.config.voxel_size

    def deskew(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        """Deskew to the end of the sweep with the current motion estimate, then range-filter.

        Returns (points (N,3) float64, intensity (N,) or None), aligned point for point.
        """
        points = frame.points
        if self.config.deskew and frame.times is not None and len(frame.times) == len(points):
            points = deskew_points(points, frame.times, self.odometry.last_delta)
        ranges = point_ranges(points)
        keep = (ranges > self.min_range) & (ranges < self.max_range)
        intensity = None if frame.intensity is None else frame.intensity[keep]
        return np.compress(keep, points, axis=0), intensity  # compress: a 2-D boolean index is 6x slower

    def register(self, frame: Frame) -> OdometryStep:
        """Register one frame; returns its pose and, when it starts one, the keyframe."""
        points, intensity = self.deskew(frame)
        if len(points) < self.config.min_points:
            return self.skip(frame.index, frame.stamp, f"{len(points)} points in range, need {self.config.min_points}")
        self.odometry.register_frame(points, np.empty(0))
        self._registered += 1
        pose = self.odometry.last_pose.copy()
        self.poses.append(pose)
        step = OdometryStep(frame.index, frame.stamp, pose)
        if self.selector.update(pose):
            self.keyframe_count += 1
            step.keyframe = FrontendKeyframe(frame.index, frame.stamp, pose, points, intensity)
        return step

    def skip(self, index: int, stamp: float, reason: str) -> OdometryStep:
        """Record a frame that cannot be registered: its pose is the constant-velocity prediction."""
        warn_skipped(index, reason)
        self.skipped.append((index, reason))
        if self._registered:
            # Advance KISS-ICP's pose by the predicted motion so the next scan starts from the right guess.
            self.odometry.last_pose = self.odometry.last_pose @ self.odometry.last_delta
        pose = self.odometry.last_pose.copy()
        self.poses.append(pose)
        return OdometryStep(index, stamp, pose, skipped=True, reason=reason)


def deskew_points(points: np.ndarray, times: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """KISS-ICP's motion compensation: point i moves by ``exp((s_i - 1) log(delta))``, s_i its time normalised
    to [0, 1] over the sweep, which brings every point into the sensor frame at the END of the sweep.

    Same result as KISS-ICP's preprocessor (to rounding), but one SE(3) exponential per distinct firing time
    (a spinning LiDAR fires a whole column at once) instead of one per point.
    """
    span = float(times.max() - times.min())
    if span <= 0.0:
        return points.copy()
    fraction, column = np.unique((times - times.min()) / span, return_inverse=True)
    rho, phi = _se3_log(delta)
    scale = fraction - 1.0
    rotations = Rotation.from_rotvec(scale[:, None] * phi).as_matrix()
    translations = np.einsum("kij,kj->ki", _so3_left_jacobian(scale[:, None] * phi), scale[:, None] * rho)
    return np.einsum("nij,nj->ni", rotations[column], points) + translations[column]


def _so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """V(phi) = I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2 for rotation vectors (..., 3), t = |phi|."""
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    k = np.zeros(phi.shape + (3,))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = phi[..., 2], -phi[..., 1], phi[..., 0]
    return np.eye(3) + a * k + b * (k @ k)


def _se3_log(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rho, phi): the twist whose exponential is ``pose`` (translation part, rotation vector)."""
    phi = Rotation.from_matrix(pose[:3, :3]).as_rotvec()
    return np.linalg.solve(_so3_left_jacobian(phi), pose[:3, 3]), phi


class _AlreadyPreprocessed:
    """Stands in for KISS-ICP's preprocessor: the front end has deskewed and cropped the scan already."""

    def preprocess(self, frame: np.ndarray, timestamps: np.ndarray, relative_motion: np.ndarray) -> np.ndarray:
        return frame
