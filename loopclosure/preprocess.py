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

from loopclosure.sparse import kernels
from odometry.base.errors import ConfigError, DataError, EmptyScanError, NonFiniteError
from odometry.base.processes import keep_freed_memory
from odometry.base.sensors import SensorProfile, get_sensor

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
        horizontal_range_below / z_below: keep only points with sqrt(x^2 + y^2) < this and z < this (metres,
            strict; the authors' NCLT filter in NCLT's own z-down frame); None: no such filter.
        arithmetic: ``"float64"`` computes everything in float64 (the same voxels whatever precision the scan
            was stored in). ``"authors-float32"`` / ``"authors-float64"`` reproduce the authors' numerics bit for
            bit (``authors``): the spherical conversion in the precision the scan was stored in (float32 for
            KITTI / USyd ``.bin`` files, float64 for NCLT and IntensityOxford), with numpy 1.21's promotion of
            a float32 angle to float64 when 360 is added or the phi offset subtracted, then float32 coordinates
            quantised by float32 sizes (``ME.utils.sparse_quantize`` on torch tensors).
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
    horizontal_range_below: float | None = None
    z_below: float | None = None
    arithmetic: Literal["float64", "authors-float32", "authors-float64"] = "float64"

    @classmethod
    def authors(cls, dataset: str = "kitti", **changes) -> PreprocessConfig:
        """The MinkUNeXt-SI authors' ``.bin`` pipeline (``datasets/pointnetvlad/pnv_raw.py`` and
        ``spherical_coords.py``; spec B.1-B.5), bit for bit: no range filter, the per-scan equalisation of
        every scan (KITTI's reflectance too), [0.1 m, 2 deg, 1.875 deg], the first point of each voxel.

        ``dataset``: ``kitti`` / ``usyd`` (float32 files), ``oxford`` (IntensityOxford, float64), ``nclt``
        (float64, plus their filter: horizontal range < 80 m and z < -0.5 m, in NCLT's z-down sensor frame, so
        give it NCLT's raw points). The phi offset is the sensor profile's (the authors': USyd 75, KITTI 88,
        NCLT 79.33, ARVC 67.5, Oxford 0 degrees). They shuffle each scan unseeded before quantising; this keeps
        the input order unless ``shuffle_seed`` is set. Their ARVC csv path is not reproduced: it returns the
        Cartesian points although it computes spherical ones. Give KITTI scans without the HDL-64E vertical
        correction (``kitti:...&correct=0``): the authors read the files as they are.

        Our default differs where it is better for SLAM: the sensor's range limits drop the self-returns and
        far outliers, reflectance already in [0, 1] is used as it is, and float64 keeps voxel boundaries
        independent of how the scan was stored.
        """
        presets = {
            "kitti": dict(arithmetic="authors-float32"),
            "usyd": dict(arithmetic="authors-float32"),
            "oxford": dict(arithmetic="authors-float64"),
            "nclt": dict(arithmetic="authors-float64", horizontal_range_below=80.0, z_below=-0.5),
        }
        if dataset.lower() not in presets:
            raise ConfigError(f"no authors' preset for dataset {dataset!r}; known: {', '.join(presets)}")
        values = dict(
            coordinates="spherical",
            feature="intensity",
            quantization=SPHERICAL_QUANTIZATION,
            voxel_feature="first",
            range_filter=False,
            equalize="always",
        )
        return cls(**{**values, **presets[dataset.lower()], **changes})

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

    @property
    def quantization_precision(self) -> type:
        return np.float64 if self.arithmetic == "float64" else np.float32

    def voxelize(self, prepared: PreparedPoints, sensor: SensorProfile | str) -> Voxels:
        """``quantize`` with this config's sizes (for ``sensor``), voxel feature and precision."""
        sizes = self.quantization_for(get_sensor(sensor))
        return quantize(prepared, sizes, self.voxel_feature, self.quantization_precision)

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
    points, intensity = _checked_shapes(points, intensity, frame)
    points = np.ascontiguousarray(points, dtype=np.float64)
    intensity = None if intensity is None else intensity.astype(np.float64)
    bad_intensity = 0 if intensity is None else int(np.count_nonzero(~np.isfinite(intensity)))
    _raise_nonfinite(_nonfinite_rows(points), bad_intensity, len(points), frame)
    return points, intensity


def _checked_shapes(points, intensity, frame: int | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, >= 3) real-valued points as an (N, 3) view and (N,) intensity (or None), in their own dtypes."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise DataError(f"points must be an (N, 3) array, got shape {points.shape}", frame=frame)
    if points.dtype.kind not in "fiu":
        raise DataError(f"points hold {points.dtype} values, expected real numbers", frame=frame)
    points = points[:, :3]
    if len(points) == 0:
        raise EmptyScanError("the scan has no points", frame=frame)
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        if intensity.dtype.kind not in "fiu":
            raise DataError(f"intensity holds {intensity.dtype} values, expected real numbers", frame=frame)
        if len(intensity) != len(points):
            raise DataError(f"{len(intensity)} intensity values for {len(points)} points", frame=frame)
    return points, intensity


def _raise_nonfinite(bad_points: int, bad_intensity: int, count: int, frame: int | None) -> None:
    if bad_points:
        raise NonFiniteError(f"{bad_points} of {count} points hold NaN or inf coordinates", frame=frame)
    if bad_intensity:
        raise NonFiniteError("intensity holds NaN or inf values", frame=frame)


def to_spherical(points: np.ndarray, phi_offset_deg: float = 0.0) -> np.ndarray:
    """(N, 3) Cartesian -> (N, 3) [r m, theta deg in [0, 360), arccos(z / r) deg - phi_offset_deg].

    numpy's own ``arctan2`` / ``arccos`` (whatever SIMD code they use on this CPU); the rest compiled, with
    the same operations in the same order as ``r = sqrt(x*x + y*y + z*z)``, ``degrees``, ``clip``.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    r, cosine = _range_and_cosine(points)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    return _spherical_rows(r, azimuth, np.arccos(cosine), phi_offset_deg)


def authors_spherical(points: np.ndarray, phi_offset_deg: float) -> np.ndarray:
    """The authors' per-point conversion (``SphericalCoords.to_spherical`` under numpy 1.21), vectorised.

    In the points' own precision: r = ``np.linalg.norm`` (``vecdot`` gives its bits), theta =
    ``rad2deg(arctan2(y, x))``, phi = ``rad2deg(arccos(z / r))``; then, as numpy 1.21 promoted a float32
    scalar combined with a Python number to float64, ``theta + 360`` (where negative) and ``phi - offset`` in
    float64. Returns float64 rows.
    """
    r = np.sqrt(np.vecdot(points, points))
    theta = np.rad2deg(np.arctan2(points[:, 1], points[:, 0])).astype(np.float64)
    theta = np.where(theta < 0, theta + 360, theta)
    with np.errstate(invalid="ignore"):  # as theirs: no clip, arccos(|z / r| > 1) is NaN (never for real r)
        phi = np.rad2deg(np.arccos(points[:, 2] / r)).astype(np.float64) - phi_offset_deg
    return np.stack([r.astype(np.float64), theta, phi], axis=1)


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
    keep_freed_memory()  # the scan's arrays reuse the last scan's pages instead of faulting in fresh ones
    config = config or PreprocessConfig()
    sensor = get_sensor(sensor)
    if config.uses_intensity and intensity is None:
        raise DataError(
            "this descriptor uses intensity (feature='intensity') but the scan has none; pass intensity or use "
            "a no-intensity variant (PreprocessConfig.variant('s'))",
            frame=frame,
        )
    given, given_intensity = _checked_shapes(points, intensity if config.uses_intensity else None, frame)
    lo = sensor.min_range if config.min_range is None else config.min_range
    hi = sensor.max_range if config.max_range is None else config.max_range
    # One compiled pass checks, converts to float64 and keeps the rows the filters pass, in input order.
    points, intensity, bad_points, bad_intensity = _kept_points(
        given,
        np.zeros(0) if given_intensity is None else given_intensity,
        given_intensity is not None,
        config.range_filter,
        float(lo),
        float(hi),
        config.arithmetic == "authors-float32",
    )
    _raise_nonfinite(bad_points, bad_intensity, len(given), frame)
    intensity = None if given_intensity is None else intensity
    if config.horizontal_range_below is not None or config.z_below is not None:
        within = _within_limits(points, config.horizontal_range_below, config.z_below)
        points, intensity = np.compress(within, points, axis=0), None if intensity is None else intensity[within]
    if len(points) == 0:
        if not config.range_filter:
            raise EmptyScanError("every point lies at the origin", frame=frame)
        ranges = np.linalg.norm(given.astype(np.float64), axis=1)
        raise EmptyScanError(
            f"no point left within the range limits [{lo:g}, {hi:g}] m of sensor {sensor.name!r} "
            f"({len(given)} points, ranges {ranges.min():.3g}-{ranges.max():.3g} m)",
            frame=frame,
        )
    if config.shuffle_seed is not None:
        order = np.random.default_rng(config.shuffle_seed).permutation(len(points))
        # np.take: ~10x faster than indexing for (N, 3) rows (numpy's fancy indexing walks them element-wise).
        points, intensity = np.take(points, order, axis=0), None if intensity is None else intensity[order]
    if config.coordinates == "cartesian":
        coords = points
    elif config.arithmetic == "float64":
        coords = to_spherical(points, sensor.phi_offset_deg)
    else:
        stored = np.float32 if config.arithmetic == "authors-float32" else np.float64
        coords = authors_spherical(points.astype(stored), sensor.phi_offset_deg)
    if intensity is None:
        return PreparedPoints(coords, np.ones(len(points), dtype=np.float32))
    if needs_equalization(intensity, sensor, config.equalize):
        return PreparedPoints(coords, intensity=intensity, curve=_equalization_curve(intensity))
    return PreparedPoints(coords, intensity.astype(np.float32))


def quantize(
    prepared: PreparedPoints, sizes: np.ndarray, voxel_feature: str = "first", precision: type = np.float64
) -> Voxels:
    """Floor-quantise (negatives included) to unique voxels in order of first occurrence, like ME.

    ``precision=np.float32``: float32 coordinates divided by float32 sizes, as ME's ``sparse_quantize`` does
    on the authors' torch tensors.
    """
    if voxel_feature not in ("first", "mean"):
        raise DataError(f"unknown voxel_feature {voxel_feature!r}; use 'first' or 'mean'")
    coordinates = np.ascontiguousarray(prepared.coordinates, dtype=precision)
    cells = _cells(coordinates, np.asarray(sizes, dtype=precision))
    first, voxel = kernels.first_occurrence(cells)
    if voxel_feature == "first":
        features = prepared.features_at(first)
    else:
        features = kernels.voxel_means(prepared.features, voxel, len(first)).astype(np.float32)
    return Voxels(np.take(cells, first, axis=0).astype(np.int32), features.reshape(-1, 1).astype(np.float32))


@numba.njit(cache=True, nogil=True)
def _nonfinite_rows(points):
    bad = 0
    for i in range(points.shape[0]):
        if not (np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2])):
            bad += 1
    return bad


@numba.njit(cache=True, nogil=True)
def _kept_points(points, intensity, has_intensity, range_filter, lo, hi, float32_origin):
    """float64 copies of the rows not at the origin (every |coordinate| below ORIGIN_EPS, compared in float32
    with ``float32_origin`` as the authors' float32 arrays did) and, with ``range_filter``, with
    ``lo <= |p| <= hi`` (|p| as ``np.linalg.norm``: ``sqrt((x*x + y*y) + z*z)``), with their intensity; and
    the counts of rows holding a NaN / inf coordinate or intensity (over all rows)."""
    n = points.shape[0]
    kept = np.empty((n, 3))
    kept_intensity = np.empty(n if has_intensity else 0)
    eps32 = np.float32(ORIGIN_EPS)
    bad_points = 0
    bad_intensity = 0
    count = 0
    for i in range(n):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if has_intensity and not np.isfinite(intensity[i]):
            bad_intensity += 1
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            bad_points += 1
            continue
        if float32_origin:
            if abs(np.float32(x)) < eps32 and abs(np.float32(y)) < eps32 and abs(np.float32(z)) < eps32:
                continue
        elif abs(x) < ORIGIN_EPS and abs(y) < ORIGIN_EPS and abs(z) < ORIGIN_EPS:
            continue
        if range_filter:
            r = np.sqrt(x * x + y * y + z * z)
            if not (r >= lo and r <= hi):
                continue
        kept[count, 0], kept[count, 1], kept[count, 2] = x, y, z
        if has_intensity:
            kept_intensity[count] = intensity[i]
        count += 1
    return kept[:count], kept_intensity[:count], bad_points, bad_intensity


def _within_limits(points: np.ndarray, horizontal_below: float | None, z_below: float | None) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    if horizontal_below is not None:
        keep &= points[:, 0] ** 2 + points[:, 1] ** 2 < horizontal_below**2
    if z_below is not None:
        keep &= points[:, 2] < z_below
    return keep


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
    return config.voxelize(prepare_points(points, intensity, sensor, config, frame), sensor)
