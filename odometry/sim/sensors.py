"""Beam layouts and ray generation of the simulated spinning LiDARs.

A sweep is ``beams x columns`` rays. All beams of a column fire together; columns fire at equal steps over
the revolution, starting behind the vehicle (azimuth pi, the seam of a KITTI scan) and turning clockwise
seen from above, as Velodyne and Ouster sensors do. Column ``c`` fires at ``c / (columns * rate_hz)``
seconds after the sweep start.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from odometry.base.errors import ConfigError
from odometry.base.sensors import SensorProfile, get_sensor

#: Sensors the simulator can render (the spinning ones; 2-D push-brooms are not simulated).
SIM_SENSORS: tuple[str, ...] = ("vlp16", "hdl32", "hdl64", "os1_128")

#: Column counts each sensor offers at 10 Hz (the first is the default).
COLUMN_OPTIONS: dict[str, tuple[int, ...]] = {
    "vlp16": (1800,),
    "hdl32": (1800,),
    "hdl64": (2048,),
    "os1_128": (1024, 2048),
}

#: One-sigma range noise of each sensor (metres), from the data sheets (+-2 cm HDL-64E, +-3 cm others).
RANGE_NOISE_M: dict[str, float] = {"vlp16": 0.03, "hdl32": 0.02, "hdl64": 0.02, "os1_128": 0.03}

#: Systematic elevation error of a unit (degrees, all beams alike). KITTI's HDL-64E scans are known to be
#: bent by an intrinsic calibration error of about 0.22 deg: the real beams point higher than the driver's
#: angles, so the points of a flat road sink with range (IMLS-SLAM and CT-ICP raise them back; KISS-ICP's
#: KITTI reader does by 0.205 deg, and so does ``kitti:`` here). The others get a smaller default.
ELEVATION_BIAS_DEG: dict[str, float] = {"vlp16": 0.1, "hdl32": 0.1, "hdl64": 0.22, "os1_128": 0.1}


@dataclass(frozen=True)
class RecordedUnit:
    """The sensor unit of a recording that ``sim:trajectory`` replays, where it differs from a new one.

    Attributes:
        max_return_m: the farthest return the recording keeps, where nearer than the data sheet's range.
        elevation_error_deg: one-sigma per-beam elevation error of that unit's calibration.
        range_offset_m: one-sigma per-beam range offset of that unit's calibration.
    """

    max_return_m: float
    elevation_error_deg: float
    range_offset_m: float


#: KITTI's HDL-64E, measured on the shared real scans (00 and 05, frames 0-9, two recording days):
#: - every scan ends at 79.4-80.4 m, with 0.6-0.9 % of its points beyond 60 m, where the data sheet's 120 m
#:   gave the simulated streets 1.7-2.5 % (and 0.5-0.8 % beyond 80 m): far points hold a scan's heading, so
#:   KISS-ICP drifted less than on KITTI;
#: - on the road 6-40 m around the car, each ring's median height against the scan's ground plane jumps
#:   from one ring to the next by 1.5-1.7 cm (0.095-0.104 deg as an angle at the ring's range; the same rings
#:   stand out on both days, so it is the unit's calibration), where a unit drawn with the defaults of
#:   `make_sim_sensor` (0.04 deg, 1 cm) gives 1.1-1.2 cm and 0.046-0.048 deg; 0.08 deg and 3 cm give
#:   1.4-1.7 cm and 0.065-0.072 deg (the rest of the real angle figure comes from the near rings).
RECORDED_UNITS: dict[str, RecordedUnit] = {"hdl64": RecordedUnit(80.0, 0.08, 0.03)}

#: Mounting height of the sensor above the road (KITTI's HDL-64E sits 1.73 m up).
MOUNT_HEIGHT_M = 1.73


def beam_elevations_deg(profile: SensorProfile) -> np.ndarray:
    """Published vertical angles (degrees, top beam first).

    The HDL-64E has two laser blocks: 32 upper beams 1/3 deg apart from +2 to -8.33 deg and 32 lower beams
    about 1/2 deg apart from -8.83 to -24.8 deg. The others are uniform (VLP-16: 2 deg steps, OS1-128
    uniform beam spacing) or listed in the profile (HDL-32E).
    """
    if profile.name == "hdl64":
        return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])
    return profile.vertical_angles_deg()


@dataclass(frozen=True, eq=False)
class SimSensor:
    """A simulated sensor: its profile plus the beam layout as built (with its calibration errors).

    Attributes:
        profile: the `SensorProfile` (range limits, intensity scale, rate).
        columns: azimuth samples per revolution.
        elevations_deg: (B,) nominal beam elevations, top first (what the data sheet says).
        elevation_errors_deg: (B,) per-beam error of the real beam against the nominal angle: the driver
            computes points from the nominal angle, so this bends the scan like an imperfect calibration.
        range_offsets_m: (B,) per-beam range bias left by the factory calibration.
        range_noise_m: one-sigma range noise.
        max_return_m: the farthest return the recording keeps (``profile.max_range`` when it keeps all the
            data sheet allows; see `RECORDED_UNITS`).
    """

    profile: SensorProfile
    columns: int
    elevations_deg: np.ndarray
    elevation_errors_deg: np.ndarray
    range_offsets_m: np.ndarray
    range_noise_m: float
    max_return_m: float

    @property
    def name(self) -> str:
        return self.profile.name

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def sweep_s(self) -> float:
        return 1.0 / self.profile.rate_hz

    def azimuths(self) -> np.ndarray:
        """(C,) azimuth of each column in radians (pi first, clockwise)."""
        return np.pi - 2.0 * np.pi * np.arange(self.columns) / self.columns

    def column_times(self) -> np.ndarray:
        """(C,) firing time of each column, seconds since the sweep start."""
        return np.arange(self.columns) * (self.sweep_s / self.columns)

    def directions(self, true_beams: bool = True) -> np.ndarray:
        """(B, C, 3) unit ray directions in the sensor frame (x forward, y left, z up), read-only.

        ``true_beams`` adds the calibration errors (where the light really goes); without it the
        nominal directions the driver assumes come back.
        """
        return self._true_directions if true_beams else self._nominal_directions

    @cached_property
    def _true_directions(self) -> np.ndarray:
        return _frozen(
            spherical_directions(np.deg2rad(self.elevations_deg + self.elevation_errors_deg), self.azimuths())
        )

    @cached_property
    def _nominal_directions(self) -> np.ndarray:
        return _frozen(spherical_directions(np.deg2rad(self.elevations_deg), self.azimuths()))


def _frozen(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def spherical_directions(elevations: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """(B, C, 3) unit vectors for every (elevation, azimuth) pair, radians."""
    cos_e, sin_e = np.cos(elevations)[:, None], np.sin(elevations)[:, None]
    out = np.empty((len(elevations), len(azimuths), 3))
    out[..., 0] = cos_e * np.cos(azimuths)[None]
    out[..., 1] = cos_e * np.sin(azimuths)[None]
    out[..., 2] = np.broadcast_to(sin_e, out.shape[:2])
    return out


def make_sim_sensor(
    name: str | SensorProfile,
    columns: int | None = None,
    calibration_seed: int = 0,
    elevation_error_deg: float = 0.04,
    range_offset_m: float = 0.01,
    elevation_bias_deg: float | None = None,
    range_noise_m: float | None = None,
    max_return_m: float | None = None,
) -> SimSensor:
    """Build a simulated sensor by name.

    Args:
        name: vlp16, hdl32, hdl64 or os1_128 (aliases accepted).
        columns: azimuth samples per revolution; one of `COLUMN_OPTIONS` (default: the first).
        calibration_seed: the unit's "serial number": draws its beam errors.
        elevation_error_deg: one-sigma per-beam elevation error (0 for an ideal sensor).
        range_offset_m: one-sigma per-beam range bias.
        elevation_bias_deg: error shared by all beams (the real beams point higher than the nominal ones);
            None takes `ELEVATION_BIAS_DEG` of the sensor, 0 for an ideal sensor.
        range_noise_m: one-sigma range noise; None takes the data-sheet value.
        max_return_m: drop returns beyond this range (None: the profile's maximum range).
    """
    profile = get_sensor(name)
    if profile.name not in SIM_SENSORS:
        raise ConfigError(f"sensor {profile.name!r} cannot be simulated; simulated sensors: {', '.join(SIM_SENSORS)}")
    options = COLUMN_OPTIONS[profile.name]
    columns = options[0] if columns is None else int(columns)
    if columns not in options:
        raise ConfigError(f"{profile.name} runs with {options} columns per revolution, not {columns}")
    elevations = beam_elevations_deg(profile)
    rng = np.random.default_rng([calibration_seed, len(elevations)])
    noise = RANGE_NOISE_M[profile.name] if range_noise_m is None else float(range_noise_m)
    bias = ELEVATION_BIAS_DEG[profile.name] if elevation_bias_deg is None else float(elevation_bias_deg)
    if noise < 0:
        raise ConfigError(f"range noise must be >= 0, got {noise}")
    return SimSensor(
        profile=profile.with_overrides(columns=columns),
        columns=columns,
        elevations_deg=elevations,
        elevation_errors_deg=rng.normal(0.0, elevation_error_deg, len(elevations)) + bias,
        range_offsets_m=rng.normal(0.0, range_offset_m, len(elevations)),
        range_noise_m=noise,
        max_return_m=profile.max_range if max_return_m is None else min(float(max_return_m), profile.max_range),
    )
