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

import numba
import numpy as np

from loopclosure.errors import DataError, EmptyScanError, NonFiniteError
from loopclosure.sensors import SensorProfile, get_sensor
from loopclosure.sparse import kernels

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


class PreparedPoints:
    """Points after filtering and conversion, before quantisation: (N, 3) float64 coordinates, (N,) float32
    features.

    Equalised features are computed when first read, so that quantisation to first points interpolates the
    equalisation curve at the voxels' first points only (the same values, for a fraction of the work).
    """

    def __init__(self, coordinates: np.ndarray, features: np.ndarray | None = None, intensity=None, curve=None):
        self.coordinates = coordinates
        self._features = features
        self._intensity, self._curve = intensity, curve

    @property
    def features(self) -> np.ndarray:
        if self._features is None:
            self._features = self.features_at(slice(None))
        return self._features

    @features.setter
    def features(self, values: np.ndarray) -> None:
        self._features, self._intensity, self._curve = values, None, None

    def features_at(self, rows) -> np.ndarray:
        if self._features is not None:
            return self._features[rows]
        return np.interp(self._intensity[rows], *self._curve).astype(np.float32)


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
    points = np.ascontiguousarray(points[:, :3], dtype=np.float64)
    if len(points) == 0:
        raise EmptyScanError("the scan has no points", frame=frame)
    bad = _nonfinite_rows(points)
    if bad:
        raise NonFiniteError(f"{bad} of {len(points)} points hold NaN or inf coordinates", frame=frame)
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
    """(N, 3) Cartesian -> (N, 3) [r m, theta deg in [0, 360), arccos(z / r) deg - phi_offset_deg].

    numpy's own ``arctan2`` / ``arccos`` (whatever SIMD code they use on this CPU); the rest compiled, with
    the same operations in the same order as ``r = sqrt(x*x + y*y + z*z)``, ``degrees``, ``clip``.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    r, cosine = _range_and_cosine(points)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    return _spherical_rows(r, azimuth, np.arccos(cosine), phi_offset_deg)


def equalize_intensity(intensity: np.ndarray) -> np.ndarray:
    """Per-scan histogram equalisation, exactly skimage's ``equalize_hist(x, nbins=256)`` on float64 input:
    values in (0, 1], monotone in the input. The 256-bin histogram is numpy's uniform-bin algorithm, compiled."""
    values = np.ascontiguousarray(intensity, dtype=np.float64).reshape(-1)
    centres, cdf = _equalization_curve(values)
    return np.interp(values, centres, cdf)


def _equalization_curve(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bin centres and cumulative distribution of ``values`` (skimage's ``cumulative_distribution``)."""
    first, last = (float(values.min()), float(values.max())) if len(values) else (0.0, 1.0)
    if first == last:  # np.histogram widens an empty range
        first, last = first - 0.5, last + 0.5
    edges = np.linspace(first, last, EQUALIZE_BINS + 1, endpoint=True)
    counts = _uniform_histogram(values, first, last, edges)
    cdf = counts.cumsum()
    return (edges[:-1] + edges[1:]) / 2.0, cdf / float(cdf[-1])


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
    lo = sensor.min_range if config.min_range is None else config.min_range
    hi = sensor.max_range if config.max_range is None else config.max_range
    keep = _kept_rows(points, config.range_filter, float(lo), float(hi))
    if len(keep) == 0:
        if not config.range_filter:
            raise EmptyScanError("every point lies at the origin", frame=frame)
        ranges = np.linalg.norm(points, axis=1)
        raise EmptyScanError(
            f"no point left within the range limits [{lo:g}, {hi:g}] m of sensor {sensor.name!r} "
            f"({len(points)} points, ranges {ranges.min():.3g}-{ranges.max():.3g} m)",
            frame=frame,
        )
    if config.shuffle_seed is not None:
        keep = keep[np.random.default_rng(config.shuffle_seed).permutation(len(keep))]
    points = points[keep]
    intensity = None if intensity is None else intensity[keep]
    coords = to_spherical(points, sensor.phi_offset_deg) if config.coordinates == "spherical" else points
    if intensity is None:
        return PreparedPoints(coords, np.ones(len(points), dtype=np.float32))
    if needs_equalization(intensity, sensor, config.equalize):
        return PreparedPoints(coords, intensity=intensity, curve=_equalization_curve(intensity))
    return PreparedPoints(coords, intensity.astype(np.float32))


def quantize(prepared: PreparedPoints, sizes: np.ndarray, voxel_feature: str = "first") -> Voxels:
    """Floor-quantise (negatives included) to unique voxels in order of first occurrence, like ME."""
    if voxel_feature not in ("first", "mean"):
        raise DataError(f"unknown voxel_feature {voxel_feature!r}; use 'first' or 'mean'")
    cells = _cells(prepared.coordinates, np.asarray(sizes, dtype=np.float64))
    first, voxel = kernels.first_occurrence(cells)
    if voxel_feature == "first":
        features = prepared.features_at(first)
    else:
        features = kernels.voxel_means(prepared.features, voxel, len(first)).astype(np.float32)
    return Voxels(cells[first].astype(np.int32), features.reshape(-1, 1).astype(np.float32))


@numba.njit(cache=True, nogil=True)
def _nonfinite_rows(points):
    bad = 0
    for i in range(points.shape[0]):
        if not (np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2])):
            bad += 1
    return bad


@numba.njit(cache=True, nogil=True)
def _kept_rows(points, range_filter, lo, hi):
    """Rows not at the origin (every |coordinate| below ORIGIN_EPS) and, with ``range_filter``, with
    ``lo <= |p| <= hi`` (|p| as ``np.linalg.norm``: ``sqrt((x*x + y*y) + z*z)``)."""
    keep = np.empty(points.shape[0], dtype=np.int64)
    count = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if abs(x) < ORIGIN_EPS and abs(y) < ORIGIN_EPS and abs(z) < ORIGIN_EPS:
            continue
        if range_filter:
            r = np.sqrt(x * x + y * y + z * z)
            if not (r >= lo and r <= hi):
                continue
        keep[count] = i
        count += 1
    return keep[:count].copy()


@numba.njit(cache=True, nogil=True)
def _range_and_cosine(points):
    n = points.shape[0]
    r = np.empty(n)
    cosine = np.empty(n)
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        r[i] = np.sqrt(x * x + y * y + z * z)
        cosine[i] = min(max(z / r[i], -1.0), 1.0)
    return r, cosine


@numba.njit(cache=True, nogil=True)
def _spherical_rows(r, azimuth, polar, phi_offset_deg):
    out = np.empty((r.shape[0], 3))
    for i in range(r.shape[0]):
        theta = azimuth[i] * (180.0 / np.pi)
        out[i, 0] = r[i]
        out[i, 1] = theta + 360.0 if theta < 0.0 else theta
        out[i, 2] = polar[i] * (180.0 / np.pi) - phi_offset_deg
    return out


@numba.njit(cache=True, nogil=True)
def _cells(coordinates, sizes):
    """``np.floor(coordinates / sizes).astype(np.int64)``."""
    out = np.empty(coordinates.shape, dtype=np.int64)
    for i in range(coordinates.shape[0]):
        for d in range(coordinates.shape[1]):
            out[i, d] = np.int64(np.floor(coordinates[i, d] / sizes[d]))
    return out


@numba.njit(cache=True, nogil=True)
def _uniform_histogram(values, first, last, edges):
    """``np.histogram(values, len(edges) - 1, (first, last))[0]``: numpy's index computation and its corrections."""
    bins = edges.shape[0] - 1
    counts = np.zeros(bins, dtype=np.int64)
    width = last - first
    for v in values:
        if not (v >= first and v <= last):
            continue
        index = np.intp(((v - first) / width) * bins)
        if index == bins:
            index -= 1
        if v < edges[index]:
            index -= 1
        elif index != bins - 1 and v >= edges[index + 1]:
            index += 1
        counts[index] += 1
    return counts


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
