"""What the readers share: URI options, stamps from file names, and named point fields -> `Frame`.

Point formats with named fields (PCD, PLY, structured ``.npy``, ROS PointCloud2) all go through
`frame_from_fields`, so every reader recognises the same field names:

- intensity: ``intensity``, ``reflectivity``, ``reflectance``, ``i``, ``remission`` (first present wins);
- per-point time: ``t``, ``time``, ``timestamp``, ``offset_time``, ``time_offset``;
- beam index: ``ring``, ``laser_id``, ``channel``, ``line``.

Names are matched case-insensitively and with CloudCompare's ``scalar_`` prefix removed.

Per-point time is turned into seconds: float fields are taken as seconds, integer fields as nanoseconds
(Ouster ``t``, Livox ``offset_time``), unless the URI option ``time_unit=s|ms|us|ns`` says otherwise.
Times that look absolute (smallest value above 1e6 s, e.g. Hesai epoch stamps) are shifted so that the
first point of the sweep is at 0; relative times are kept as the driver wrote them.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import get_args

import numpy as np

from loopclosure.errors import ConfigError, DataError, FileFormatError
from loopclosure.sensors import SensorProfile, get_sensor
from odometry.datasets import SequenceURI
from odometry.frame import DEFAULT_NONFINITE_POLICY, Frame, NonFinitePolicy, make_frame

INTENSITY_NAMES = ("intensity", "reflectivity", "reflectance", "i", "remission")
TIME_NAMES = ("t", "time", "timestamp", "offset_time", "time_offset")
RING_NAMES = ("ring", "laser_id", "channel", "line")

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}

# Epoch stamps in a file name: the unit is told by the magnitude (seconds since 1973 and later).
_STAMP_SCALES = ((1e17, 1e-9), (1e14, 1e-6), (1e11, 1e-3), (1e8, 1.0))


def nonfinite_option(uri: SequenceURI) -> NonFinitePolicy:
    """The ``nonfinite=drop|raise`` option (default drop, with a `NonFinitePointsWarning` count)."""
    policy = uri.option("nonfinite", DEFAULT_NONFINITE_POLICY)
    if policy not in get_args(NonFinitePolicy):
        raise ConfigError(f"nonfinite={policy!r} in {uri.text!r}: expected drop or raise")
    return policy  # type: ignore[return-value]


def sensor_option(uri: SequenceURI, default: str) -> SensorProfile:
    return get_sensor(uri.option("sensor", default))


def int_option(uri: SequenceURI, key: str, default: int | None = None) -> int | None:
    value = uri.option(key)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"{key}={value!r} in {uri.text!r}: expected an integer") from None


def bool_option(uri: SequenceURI, key: str, default: bool) -> bool:
    value = uri.option(key)
    if value is None:
        return default
    if value.lower() in {"1", "true", "yes", "on", ""}:
        return True
    if value.lower() in {"0", "false", "no", "off"}:
        return False
    raise ConfigError(f"{key}={value!r} in {uri.text!r}: expected 0 or 1")


def list_option(uri: SequenceURI, key: str, default: tuple[str, ...]) -> tuple[str, ...]:
    value = uri.option(key)
    if not value:
        return default
    return tuple(part.strip() for part in value.split(","))


def time_unit_option(uri: SequenceURI) -> str:
    unit = uri.option("time_unit", "auto")
    if unit != "auto" and unit not in TIME_UNITS:
        raise ConfigError(f"time_unit={unit!r} in {uri.text!r}: expected auto, s, ms, us or ns")
    return unit


def stamp_from_name(stem: str) -> float | None:
    """Seconds of an epoch stamp written as a file name (s, ms, us or ns told by magnitude), or None
    when the name is not a number or too small to be an epoch stamp (``000042`` is an index)."""
    try:
        value = float(stem)
    except ValueError:
        return None
    for threshold, scale in _STAMP_SCALES:
        if value >= threshold:
            return value * scale
    return None


def parse_stamp(text: str) -> float:
    """Seconds of a stamp column or file name: an epoch stamp in any unit (see `stamp_from_name`), else
    the number as it is (already seconds, e.g. since the start of the run)."""
    stamp = stamp_from_name(text)
    return float(text) if stamp is None else stamp


def sort_by_name(files: list[Path]) -> list[Path]:
    """By number when every stem is a number (so ``9`` sorts before ``10``), otherwise by name."""
    if all(is_number(p.stem) for p in files):
        return sorted(files, key=lambda p: (float(p.stem), p.name))
    return sorted(files)


def _pick(fields: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray | None:
    # CloudCompare writes PLY scalar fields as "scalar_<name>".
    lowered = {key.lower().removeprefix("scalar_"): key for key in fields}
    for name in names:
        if name in lowered:
            return fields[lowered[name]]
    return None


def times_to_seconds(values: np.ndarray, unit: str = "auto") -> np.ndarray:
    if unit == "auto":
        unit = "s" if np.issubdtype(values.dtype, np.floating) else "ns"
    seconds = values.astype(np.float64) * TIME_UNITS[unit]
    finite = seconds[np.isfinite(seconds)]
    if len(finite) and finite.min() > 1e6:
        seconds = seconds - finite.min()
    return seconds


def frame_from_fields(
    fields: dict[str, np.ndarray],
    *,
    source: str | PathLike[str],
    index: int = 0,
    stamp: float = 0.0,
    gt_pose: np.ndarray | None = None,
    nonfinite: NonFinitePolicy = DEFAULT_NONFINITE_POLICY,
    time_unit: str = "auto",
) -> Frame:
    """Build a frame from named per-point arrays (names as in the module docstring; case-insensitive)."""
    xyz = [_pick(fields, (axis,)) for axis in "xyz"]
    if any(column is None for column in xyz):
        raise DataError(f"point fields {sorted(fields)} lack one of x, y, z", path=source, frame=index)
    points = np.column_stack([np.asarray(column, dtype=np.float64) for column in xyz])
    times = _pick(fields, TIME_NAMES)
    return make_frame(
        points,
        _pick(fields, INTENSITY_NAMES),
        None if times is None else times_to_seconds(np.asarray(times), time_unit),
        stamp=stamp,
        gt_pose=gt_pose,
        index=index,
        ring=_pick(fields, RING_NAMES),
        source=source,
        nonfinite=nonfinite,
    )


def structured_to_fields(array: np.ndarray) -> dict[str, np.ndarray]:
    """Named columns of a structured array (multi-count fields keep their first element)."""
    out = {}
    for name in array.dtype.names or ():
        column = array[name]
        out[name] = column[:, 0] if column.ndim > 1 else column
    return out


def read_csv_table(path: Path) -> tuple[list[str] | None, list[list[str]]]:
    """(header or None, rows of strings) of a small CSV; commas or whitespace separate values, and a first
    line that is not all numbers is the header."""
    path = Path(path)
    if not path.is_file():
        raise DataError("CSV file does not exist", path=path)
    lines = [line.strip() for line in path.read_text().splitlines()]
    lines = [line for line in lines if line and not line.startswith("#")]
    if not lines:
        raise FileFormatError("CSV file is empty", path=path)
    split = (lambda line: [v.strip() for v in line.split(",")]) if "," in lines[0] else str.split
    rows = [split(line) for line in lines]
    header = None
    if not all(is_number(v) for v in rows[0]):
        header, rows = [name.lower() for name in rows[0]], rows[1:]
    width = len(header) if header else len(rows[0]) if rows else 0
    for number, row in enumerate(rows, start=2 if header else 1):
        if len(row) != width:
            raise FileFormatError(f"line {number} has {len(row)} values, expected {width}", path=path)
    return header, rows


def is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def numeric_columns(rows: list[list[str]], path: Path) -> np.ndarray:
    try:
        return np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
    except ValueError as err:
        raise FileFormatError(f"non-numeric value: {err}", path=path) from None


def column_index(header: list[str] | None, name: str, path: Path) -> int:
    """Position of a column given by header name or by number."""
    if name.isdigit():
        return int(name)
    if header is None or name.lower() not in header:
        raise FileFormatError(f"no column {name!r} (columns: {header})", path=path)
    return header.index(name.lower())
