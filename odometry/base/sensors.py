"""Sensor profiles: what a LiDAR looks like to the rest of the library.

The descriptor needs the spherical phi offset (MinkUNeXt-SI maps each sensor's vertical field of view to
about [0, FoV] degrees), the range limits and the intensity scale; the simulator needs the beam layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from odometry.base.errors import ConfigError


@dataclass(frozen=True)
class SensorProfile:
    """A LiDAR model.

    Attributes:
        name: registry key, e.g. ``"hdl64"``.
        beams: number of laser rows (0 for a scanner accumulated over time, such as a 2-D push-broom).
        vfov_up_deg / vfov_down_deg: vertical field of view, degrees above and below the horizon
            (``vfov_down_deg`` is negative).
        phi_offset_deg: subtracted from the polar angle arccos(z/r) by the spherical preprocessing (the
            paper's per-dataset offsets: VLP-16 75, HDL-64E 88, HDL-32E 79.33, OS1-128 67.5, Oxford 0;
            ``90 - vfov_up_deg``, so phi starts at 0 on the top beam).
        min_range / max_range: metres; returns outside are dropped by the descriptor's range filter.
        intensity_max: the scale the sensor reports intensity in (1.0 for KITTI-style reflectance,
            255 for 8-bit, 4095 or more for Ouster 16-bit signal); the descriptor equalises per scan unless
            ``intensity_normalized`` says the values already lie in [0, 1].
        intensity_dtype: numpy dtype name of the raw intensity.
        columns: horizontal samples per revolution (the simulator's azimuth resolution).
        rate_hz: revolutions per second.
        beam_angles_deg: explicit vertical angles of the beams, top to bottom; uniform spacing over the
            field of view when empty.
        quantization: per-axis quantisation sizes [r m, theta deg, phi deg] the descriptor uses for this
            sensor; None keeps the descriptor's default.
    """

    name: str
    beams: int
    vfov_up_deg: float
    vfov_down_deg: float
    phi_offset_deg: float
    min_range: float
    max_range: float
    intensity_max: float
    intensity_dtype: str = "float32"
    columns: int = 2048
    rate_hz: float = 10.0
    beam_angles_deg: tuple[float, ...] = field(default=())
    quantization: tuple[float, float, float] | None = None

    @property
    def intensity_normalized(self) -> bool:
        return self.intensity_max == 1.0

    @property
    def vertical_fov_deg(self) -> float:
        return self.vfov_up_deg - self.vfov_down_deg

    def vertical_angles_deg(self) -> np.ndarray:
        """Elevation of each beam (degrees), top beam first."""
        if self.beam_angles_deg:
            return np.asarray(self.beam_angles_deg, dtype=np.float64)
        return np.linspace(self.vfov_up_deg, self.vfov_down_deg, self.beams)

    def with_overrides(self, **changes) -> SensorProfile:
        return replace(self, **changes)


def _hdl32_angles() -> tuple[float, ...]:
    # HDL-32E: 32 beams, 1.33 deg apart from +10.67 down to -30.67 deg.
    return tuple(float(a) for a in np.round(np.linspace(10.67, -30.67, 32), 4))


def _upside_down(angles: tuple[float, ...]) -> tuple[float, ...]:
    """The beam elevations of a LiDAR mounted upside down, seen in a z-up frame (top beam first)."""
    return tuple(-a for a in reversed(angles))


SENSORS: dict[str, SensorProfile] = {
    "vlp16": SensorProfile(
        "vlp16",
        16,
        15.0,
        -15.0,
        75.0,
        0.5,
        100.0,
        255.0,
        "uint8",
        columns=1800,
    ),
    "hdl32": SensorProfile(
        "hdl32",
        32,
        10.67,
        -30.67,
        79.33,
        1.0,
        80.0,
        255.0,
        "uint8",
        columns=1800,
        beam_angles_deg=_hdl32_angles(),
    ),
    # NCLT's HDL-32E hangs upside down: in the reader's z-up frame (about the optical centre) its beams
    # span +30.67..-10.67 deg, so the polar angle arccos(z/r) runs 59.33..100.67 deg.
    "nclt_hdl32": SensorProfile(
        "nclt_hdl32",
        32,
        30.67,
        -10.67,
        59.33,
        1.0,
        80.0,
        255.0,
        "uint8",
        columns=1800,
        beam_angles_deg=_upside_down(_hdl32_angles()),
    ),
    "hdl64": SensorProfile("hdl64", 64, 2.0, -24.8, 88.0, 2.5, 120.0, 1.0, "float32", columns=2048),
    "os1_128": SensorProfile(
        "os1_128",
        128,
        22.5,
        -22.5,
        67.5,
        2.0,
        60.0,
        4095.0,
        "uint16",
        columns=1024,
    ),
    "lms151": SensorProfile("lms151", 0, 90.0, -90.0, 0.0, 0.5, 50.0, 1.0, "float32", columns=541, rate_hz=50.0),
    "generic": SensorProfile("generic", 0, 90.0, -90.0, 0.0, 0.0, 200.0, 1.0, "float32"),
}

SENSOR_ALIASES: dict[str, str] = {
    "vlp-16": "vlp16",
    "velodyne16": "vlp16",
    "usyd": "vlp16",
    "hdl-32e": "hdl32",
    "hdl32e": "hdl32",
    "nclt": "nclt_hdl32",
    "hdl-64e": "hdl64",
    "hdl64e": "hdl64",
    "kitti": "hdl64",
    "os1-128": "os1_128",
    "os1128": "os1_128",
    "ouster": "os1_128",
    "arvc": "os1_128",
    "lms-151": "lms151",
    "sick": "lms151",
    "oxford": "lms151",
}


def get_sensor(name: str | SensorProfile) -> SensorProfile:
    """Look a sensor profile up by name or alias (case-insensitive); profiles pass through."""
    if isinstance(name, SensorProfile):
        return name
    key = name.strip().lower()
    key = SENSOR_ALIASES.get(key, key)
    if key not in SENSORS:
        known = ", ".join(sorted(SENSORS))
        raise ConfigError(f"unknown sensor {name!r}; known sensors: {known}")
    return SENSORS[key]
