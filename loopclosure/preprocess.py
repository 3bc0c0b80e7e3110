"""MinkUNeXt-SI input preprocessing: range filter, spherical coordinates, intensity equalisation, voxels.

Follows the authors' pipeline (spec B.2-B.5), vectorised:

1. drop points with every |x|, |y|, |z| below 1e-4 (padding and "removed" points in the authors' data);
2. keep points whose Euclidean range lies in the sensor profile's [min_range, max_range] (the paper's 2-60 m
   for the OS1-128; the authors' ``.bin`` loader applies no filter, spec G.11);
3. Cartesian -> spherical: r (m), theta = atan2(y, x) in [0, 360) deg, phi = arccos(z / r) deg minus the
   sensor's ``phi_offset_deg``;
4. per-scan histogram equalisation of the intensity (skimage, 256 bins, float64) unless the sensor already
   reports it in [0, 1];
5. floor-quantisation with per-axis sizes, one voxel per occupied cell, the feature of the *first* point
   in input order (MinkowskiEngine's ``sparse_quantize``) or the per-voxel mean (MinkLoc3D-SI evaluation).

The authors shuffle each cloud with an unseeded ``np.random.shuffle`` before quantisation, so their
"first point" is random. Here the input order is kept by default (same scan, same descriptor); set
``PreprocessConfig.shuffle_seed`` to reproduce the shuffle with a seeded generator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from loopclosure.errors import DataError, EmptyScanError, NonFiniteError
from loopclosure.sensors import SensorProfile, get_sensor

SPHERICAL_QUANTIZATION: tuple[float, float, float] = (0.1, 2.0, 1.875)
"""[r m, theta deg, phi deg]: the paper's USyd spherical grid, the authors' single global setting."""
CARTESIAN_QUANTIZATION: tuple[float, float, float] = (0.1, 0.1, 0.1)
"""Metres: the paper's Cartesian USyd setting (Table 'Quantization size values')."""
OXFORD_BENCHMARK_QUANTIZATION: tuple[float, float, float] = (0.01, 0.01, 0.01)
"""The PointNetVLAD Oxford benchmark clouds are normalised to [-1, 1], hence 0.01."""
ORIGIN_EPS = 1e-4
EQUALIZE_BINS = 256

Variant = Literal["si", "s", "i", "cartesian"]


@dataclass(frozen=True)
class PreprocessConfig:
    """How a scan becomes the network's sparse input.

    Attributes:
        coordinates: ``"spherical"`` (r, theta, phi; the paper) or ``"cartesian"`` (x, y, z).
        feature: ``"intensity"`` (the equalised intensity, the SI model's only input channel) or ``"ones"``.
        quantization: per-axis voxel sizes in the units of ``coordinates``. None: the sensor profile's
            ``quantization`` for spherical input, else ``SPHERICAL_QUANTIZATION`` / ``CARTESIAN_QUANTIZATION``.
        voxel_feature: ``"first"`` (the authors': the first point of each voxel in input order) or ``"mean"``.
        shuffle_seed: None keeps the input order; an int shuffles each scan with
            ``np.random.default_rng(shuffle_seed)`` first, as the authors do (unseeded) before quantising.
        range_filter: drop points outside [min_range, max_range].
        min_range / max_range: metres; None takes the sensor profile's limits.
        equalize: ``"auto"`` equalises unless the sensor profile says intensity lies in [0, 1] and the values
            do; ``"always"`` / ``"never"`` force it.
    """

    coordinates: Literal["spherical", "cartesian"] = "spherical"
    feature: Literal["intensity", "ones"] = "intensity"
    quantization: tuple[float, float, float] | None = None
    voxel_feature: Literal["first", "mean"] = "first"
    shuffle_seed: int | None = None
    range_filter: bool = True
    min_range: float | None = None
    max_range: float | None = None
    equalize: Literal["auto", "always", "never"] = "auto"

    @classmethod
    def variant(cls, name: Variant, **changes) -> PreprocessConfig:
        """The paper's variants: SI (default), S (spherical, ones), I (Cartesian + intensity), Cartesian."""
        presets = {
            "si": dict(coordinates="spherical", feature="intensity"),
            "s": dict(coordinates="spherical", feature="ones"),
            "i": dict(coordinates="cartesian", feature="intensity"),
            "cartesian": dict(coordinates="cartesian", feature="ones"),
        }
        if name.lower() not in presets:
            raise DataError(f"unknown preprocessing variant {name!r}; known: {', '.join(presets)}")
        return cls(**{**presets[name.lower()], **changes})

    @classmethod
    def oxford_benchmark(cls, intensity: bool = False, **changes) -> PreprocessConfig:
        """The PointNetVLAD Oxford clouds: normalised to [-1, 1], so Cartesian 0.01 and no metric range filter."""
        feature = "intensity" if intensity else "ones"
        values = dict(coordinates="cartesian", feature=feature, quantization=OXFORD_BENCHMARK_QUANTIZATION)
        return cls(**{**values, "range_filter": False, **changes})

    @property
    def uses_intensity(self) -> bool:
        return self.feature == "intensity"

    def quantization_for(self, sensor: SensorProfile) -> np.ndarray:
        if self.quantization is not None:
            sizes = self.quantization
        elif self.coordinates == "spherical":
            sizes = sensor.quantization or SPHERICAL_QUANTIZATION
        else:
            sizes = CARTESIAN_QUANTIZATION
        return np.asarray(sizes, dtype=np.float64)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PreprocessConfig:
        values = dict(values)
        if values.get("quantization") is not None:
            values["quantization"] = tuple(float(q) for q in values["quantization"])
        return cls(**values)


@dataclass
class PreparedPoints:
    """Points after filtering and conversion, before quantisation: (N, 3) float64 and (N,) float32."""

    coordinates: np.ndarray
    features: np.ndarray


@dataclass
class Voxels:
    """The network's input for one scan: (M, 3) int32 voxel indices and (M, 1) float32 features."""

    coordinates: np.ndarray
    features: np.ndarray


def validate_scan(points: np.ndarray, intensity: np.ndarray | None, frame: int | None = None) -> tuple:
    """Shape, emptiness and finiteness checks; returns float64 points and float64 intensity (or None)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise DataError(f"points must be an (N, 3) array, got shape {points.shape}", frame=frame)
    points = points[:, :3].astype(np.float64, copy=False)
    if len(points) == 0:
        raise EmptyScanError("the scan has no points", frame=frame)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise NonFiniteError(f"{int(bad.sum())} of {len(points)} points hold NaN or inf coordinates", frame=frame)
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float64).reshape(-1)
        if len(intensity) != len(points):
            raise DataError(f"{len(intensity)} intensity values for {len(points)} points", frame=frame)
        if not np.isfinite(intensity).all():
            raise NonFiniteError("intensity holds NaN or inf values", frame=frame)
    return points, intensity


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    ranges = np.linalg.norm(points, axis=1)
    return (ranges >= min_range) & (ranges <= max_range)


def to_spherical(points: np.ndarray, phi_offset_deg: float = 0.0) -> np.ndarray:
    """(N, 3) Cartesian -> (N, 3) [r m, theta deg in [0, 360), arccos(z / r) deg - phi_offset_deg]."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = np.sqrt(x * x + y * y + z * z)
    theta = np.degrees(np.arctan2(y, x))
    theta = np.where(theta < 0.0, theta + 360.0, theta)
    phi = np.degrees(np.arccos(np.clip(z / r, -1.0, 1.0))) - phi_offset_deg
    return np.stack([r, theta, phi], axis=1)


def equalize_intensity(intensity: np.ndarray) -> np.ndarray:
    """Per-scan histogram equalisation (skimage, 256 bins on float64): values in (0, 1], monotone in the input."""
    from skimage.exposure import equalize_hist

    return equalize_hist(np.asarray(intensity, dtype=np.float64), nbins=EQUALIZE_BINS)


def needs_equalization(intensity: np.ndarray, sensor: SensorProfile, mode: str) -> bool:
    if mode != "auto":
        return mode == "always"
    already_unit = sensor.intensity_normalized and intensity.min() >= 0.0 and intensity.max() <= 1.0
    return not already_unit


def prepare_points(
    points: np.ndarray,
    intensity: np.ndarray | None,
    sensor: SensorProfile | str,
    config: PreprocessConfig | None = None,
    frame: int | None = None,
) -> PreparedPoints:
    """Filter and convert one scan (steps 1-4 of the module docstring)."""
    config = config or PreprocessConfig()
    sensor = get_sensor(sensor)
    if config.uses_intensity and intensity is None:
        raise DataError(
            "this descriptor uses intensity (feature='intensity') but the scan has none; pass intensity or use "
            "a no-intensity variant (PreprocessConfig.variant('s'))",
            frame=frame,
        )
    points, intensity = validate_scan(points, intensity if config.uses_intensity else None, frame)
    keep = ~(np.abs(points) < ORIGIN_EPS).all(axis=1)
    if config.range_filter:
        lo = sensor.min_range if config.min_range is None else config.min_range
        hi = sensor.max_range if config.max_range is None else config.max_range
        keep &= range_mask(points, lo, hi)
        if not keep.any():
            ranges = np.linalg.norm(points, axis=1)
            raise EmptyScanError(
                f"no point left within the range limits [{lo:g}, {hi:g}] m of sensor {sensor.name!r} "
                f"({len(points)} points, ranges {ranges.min():.3g}-{ranges.max():.3g} m)",
                frame=frame,
            )
    elif not keep.any():
        raise EmptyScanError("every point lies at the origin", frame=frame)
    if config.shuffle_seed is not None:
        keep = np.flatnonzero(keep)
        keep = keep[np.random.default_rng(config.shuffle_seed).permutation(len(keep))]
    points = points[keep]
    intensity = None if intensity is None else intensity[keep]
    coords = to_spherical(points, sensor.phi_offset_deg) if config.coordinates == "spherical" else points
    if intensity is None:
        features = np.ones(len(points), dtype=np.float32)
    elif needs_equalization(intensity, sensor, config.equalize):
        features = equalize_intensity(intensity).astype(np.float32)
    else:
        features = intensity.astype(np.float32)
    return PreparedPoints(coords, features)


def linear_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per cell (row-major over the bounding box): a 1-D unique is far faster than a row-wise one."""
    low = cells.min(axis=0)
    span = cells.max(axis=0) - low + 1
    shifted = cells - low
    return (shifted[:, 0] * span[1] + shifted[:, 1]) * span[2] + shifted[:, 2]


def quantize(prepared: PreparedPoints, sizes: np.ndarray, voxel_feature: str = "first") -> Voxels:
    """Floor-quantise (negatives included) to unique voxels in order of first occurrence, like ME."""
    cells = np.floor(prepared.coordinates / sizes).astype(np.int64)
    _, first, inverse = np.unique(linear_keys(cells), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    coordinates = cells[first[order]].astype(np.int32)
    if voxel_feature == "first":
        features = prepared.features[first[order]]
    elif voxel_feature == "mean":
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        voxel_of_point = rank[inverse.reshape(-1)]
        sums = np.bincount(voxel_of_point, weights=prepared.features, minlength=len(order))
        counts = np.bincount(voxel_of_point, minlength=len(order))
        features = (sums / counts).astype(np.float32)
    else:
        raise DataError(f"unknown voxel_feature {voxel_feature!r}; use 'first' or 'mean'")
    return Voxels(coordinates, features.reshape(-1, 1).astype(np.float32))


def preprocess(
    points: np.ndarray,
    intensity: np.ndarray | None,
    sensor: SensorProfile | str,
    config: PreprocessConfig | None = None,
    frame: int | None = None,
) -> Voxels:
    """One scan -> the network's voxels (all steps)."""
    config = config or PreprocessConfig()
    sensor = get_sensor(sensor)
    prepared = prepare_points(points, intensity, sensor, config, frame)
    return quantize(prepared, config.quantization_for(sensor), config.voxel_feature)
