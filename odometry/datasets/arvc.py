"""ARVC (Universidad Miguel Hernández) outdoor runs: Ouster OS1-128 scans as CSV, with GPS positions.

Assumed layout (the one MinkUNeXt-SI's scripts read; the public release is not reachable from here)::

    ROOT/robot0/lidar/data/<timestamp>.csv    one scan per file: x,y,z,intensity (header line optional)
    ROOT/robot0/gps/data.csv                  one fix per line, with a header (see below)

URI: ``arvc:ROOT`` with options:

- ``fields=x,y,z,intensity``: names of the scan CSV columns in order (``_`` skips one; ``time``/``t`` and
  ``ring`` are kept too). Default: the CSV's own header when it has one, else ``x,y,z,intensity``.
  Intensity stays in the OS1's 16-bit scale (the ``os1_128`` profile).
- ``scans=robot0/lidar/data`` and ``gps=robot0/gps/data.csv``: other places (relative to ROOT or absolute).
- ``gps_columns=timestamp,x,y[,z]``: the GPS CSV columns holding time and position, by header name or
  number. Default: the first of ``timestamp``/``time``/``stamp``, and ``x``/``easting``/``utm_x``,
  ``y``/``northing``/``utm_y`` (metres), or else ``latitude``/``lat`` and ``longitude``/``lon`` (degrees,
  turned into metres east/north of the first fix by an equirectangular projection, exact to well under
  a millimetre over a campus) with ``altitude``/``alt`` when present.
- ``outside=drop|keep``: scans outside the GPS time span are dropped (default), or kept, in which case
  `positions` is None unless every scan is covered.
- ``sensor=os1_128``, ``nonfinite=drop|raise``, ``time_unit=auto|s|ms|us|ns``.

Positions are linearly interpolated to each scan stamp; stamps of file names and of the GPS column are
epoch stamps whose unit (s, ms, us, ns) is told by magnitude. GPS fixes holding NaN (dropouts) are left out
and the rest sorted by time; scan stamps must strictly increase in file order. No orientation ground truth
exists.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from odometry.base.errors import ConfigError, DataError, EmptyScanError, FileFormatError
from odometry.base.files import decode_text, reading
from odometry.base.sensors import SensorProfile
from odometry.datasets import SequenceURI
from odometry.datasets.common import (
    column_index,
    fields_option,
    frame_from_fields,
    is_number,
    list_option,
    name_stamps_checked,
    nonfinite_option,
    numeric_columns,
    read_csv_table,
    sensor_option,
    sort_by_name,
    stamp_column,
    stamp_from_name,
    time_unit_option,
)
from odometry.frame import FileSequence, Frame, NonFinitePolicy

EARTH_RADIUS_M = 6_378_137.0
_TIME_NAMES = ("timestamp", "time", "stamp", "utime")
_METRIC_NAMES = (("x", "easting", "utm_x", "east"), ("y", "northing", "utm_y", "north"), ("z", "altitude", "alt"))
_LATLON_NAMES = (("latitude", "lat"), ("longitude", "lon", "lng"), ("altitude", "alt", "height"))

OPTIONS = frozenset({"fields", "scans", "gps", "gps_columns", "outside", "sensor", "nonfinite", "time_unit"})


def _first(header: list[str], names: tuple[str, ...]) -> int | None:
    return next((header.index(n) for n in names if n in header), None)


def read_gps(path: Path, columns: tuple[str, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """(stamps in seconds, positions (M, 3) in metres) of a GPS CSV, sorted by time."""
    header, rows, lines = read_csv_table(path)
    if not rows:
        raise FileFormatError("GPS CSV has no row", path=path)
    latlon = False
    if columns:
        if len(columns) not in (3, 4):
            raise ConfigError("gps_columns= takes timestamp,x,y or timestamp,x,y,z", path=path)
        index = [column_index(header, name, path) for name in columns]
    elif header is None:
        raise FileFormatError("GPS CSV has no header: name its columns with gps_columns=", path=path)
    else:
        index = [_first(header, _TIME_NAMES), _first(header, _METRIC_NAMES[0]), _first(header, _METRIC_NAMES[1])]
        height = _first(header, _METRIC_NAMES[2])
        if index[1] is None or index[2] is None:
            latlon = True
            index[1:] = [_first(header, _LATLON_NAMES[0]), _first(header, _LATLON_NAMES[1])]
            height = _first(header, _LATLON_NAMES[2])
        if None in index:
            raise FileFormatError(f"cannot find time and position columns in {header}; use gps_columns=", path=path)
        index += [] if height is None else [height]
    if max(index) >= len(rows[0]):
        raise FileFormatError(f"no column {max(index)}: the rows hold {len(rows[0])} values", path=path)
    stamps = stamp_column([row[index[0]] for row in rows], lines, path)
    values = numeric_columns([[row[k] for k in index[1:]] for row in rows], lines, path)
    if values.shape[1] == 2:
        values = np.column_stack([values, np.zeros(len(values))])
    keep = np.isfinite(stamps) & np.isfinite(values).all(axis=1)
    if not keep.any():
        raise FileFormatError("GPS CSV holds no fix with a finite time and position", path=path)
    stamps, values, kept_lines = stamps[keep], values[keep], np.asarray(lines)[keep]
    if latlon:
        bad = np.flatnonzero((np.abs(values[:, 0]) > 90) | (np.abs(values[:, 1]) > 180))
        if len(bad):
            raise FileFormatError(
                f"line {kept_lines[bad[0]]}: latitude {values[bad[0], 0]} / longitude {values[bad[0], 1]} out of range",
                path=path,
            )
        values = latlon_to_local(values)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], values[order]


def latlon_to_local(lat_lon_alt: np.ndarray) -> np.ndarray:
    """Metres east, north and up of the first fix (equirectangular projection about it)."""
    lat0, lon0, alt0 = lat_lon_alt[0]
    east = np.radians(lat_lon_alt[:, 1] - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    north = np.radians(lat_lon_alt[:, 0] - lat0) * EARTH_RADIUS_M
    return np.column_stack([east, north, lat_lon_alt[:, 2] - alt0])


def read_scan_csv(path: Path, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Named columns of one scan CSV (numpy's C parser: an OS1-128 scan has 131,072 lines)."""
    if not path.is_file():
        raise DataError("scan file does not exist", path=path)
    with reading(path, "scan CSV"), open(path, "rb") as handle:
        first = decode_text(handle.readline(), path, "scan CSV").strip()
    if not first:
        raise EmptyScanError("scan file is empty", path=path)
    delimiter = "," if "," in first else None
    parts = [v.strip() for v in first.split(delimiter)]
    header = None if all(is_number(v) for v in parts) else [v.lower() for v in parts]
    if header is not None and len(set(header)) != len(header):
        raise FileFormatError(f"header {first!r} names a column twice", path=path)
    names = fields or tuple(header or ("x", "y", "z", "intensity"))
    try:
        with warnings.catch_warnings():  # a header-only file is an empty scan, reported below
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(path, delimiter=delimiter, skiprows=0 if header is None else 1, ndmin=2)
    except ValueError as err:
        raise FileFormatError(f"not a numeric CSV scan: {err}", path=path) from None
    except OSError as err:
        raise DataError(f"cannot read the scan CSV: {err.strerror or err}", path=path) from None
    if table.size == 0:
        table = np.zeros((0, len(names)))
    if table.shape[1] != len(names):
        raise FileFormatError(f"{table.shape[1]} columns, fields are {','.join(names)}", path=path)
    return {name: table[:, k] for k, name in enumerate(names) if name != "_"}


class ArvcSequence(FileSequence):
    def __init__(
        self,
        files: list[Path],
        stamps: np.ndarray,
        positions: np.ndarray | None,
        sensor: SensorProfile,
        name: str,
        fields: tuple[str, ...] = (),
        nonfinite: NonFinitePolicy = "drop",
        time_unit: str = "auto",
    ):
        self.files = files
        self._stamps = stamps
        self._positions = positions
        self.sensor = sensor
        self.name = name
        self.fields = fields
        self.nonfinite = nonfinite
        self.time_unit = time_unit

    @property
    def positions(self) -> np.ndarray | None:
        if self._positions is None or not np.isfinite(self._positions).all():
            return None
        return self._positions

    def _load(self, index: int) -> Frame:
        path = self.files[index]
        return frame_from_fields(
            read_scan_csv(path, self.fields),
            source=path,
            index=index,
            stamp=self._stamps[index],
            nonfinite=self.nonfinite,
            time_unit=self.time_unit,
        )


def _resolve(root: Path, value: str) -> Path:
    path = Path(value).expanduser()
    return path if path.is_absolute() else root / path


def open_arvc(uri: SequenceURI) -> ArvcSequence:
    root = Path(uri.path).expanduser()
    scan_dir = _resolve(root, uri.option("scans", "robot0/lidar/data"))
    if not scan_dir.is_dir():
        raise DataError("scan folder does not exist", path=scan_dir)
    files = sort_by_name(list(scan_dir.glob("*.csv")))
    if not files:
        raise DataError("no <timestamp>.csv scan in the folder", path=scan_dir)
    sensor = sensor_option(uri, "os1_128")
    named = [stamp_from_name(p.stem) for p in files]
    stamps = (
        name_stamps_checked(np.asarray(named, dtype=np.float64), files)
        if all(s is not None for s in named)
        else np.arange(len(files), dtype=np.float64) / sensor.rate_hz
    )
    outside = uri.option("outside", "drop")
    if outside not in {"keep", "drop"}:
        raise ConfigError(f"outside={outside!r} in {uri.text!r}: expected keep or drop")
    positions = None
    gps_path = _resolve(root, uri.option("gps", "robot0/gps/data.csv"))
    if uri.option("gps") or gps_path.is_file():
        gps_stamps, gps_positions = read_gps(gps_path, list_option(uri, "gps_columns", ()))
        inside = (stamps >= gps_stamps[0]) & (stamps <= gps_stamps[-1])
        if outside == "drop":
            files, stamps, inside = (
                [f for f, ok in zip(files, inside, strict=True) if ok],
                stamps[inside],
                inside[inside],
            )
            if not files:
                raise DataError("no scan inside the GPS time span", path=gps_path)
        positions = np.column_stack([np.interp(stamps, gps_stamps, gps_positions[:, k]) for k in range(3)])
        positions[~inside] = np.nan
    return ArvcSequence(
        files,
        stamps,
        positions,
        sensor,
        name=f"arvc-{root.name}",
        fields=fields_option(uri),
        nonfinite=nonfinite_option(uri),
        time_unit=time_unit_option(uri),
    )
