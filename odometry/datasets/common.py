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
from typing import NamedTuple, get_args

import numpy as np

from odometry.base.errors import ConfigError, DataError, FileFormatError
from odometry.base.files import numbered_lines, read_text
from odometry.base.pose_files import check_stamps
from odometry.base.sensors import SensorProfile, get_sensor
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


def fields_option(uri: SequenceURI) -> tuple[str, ...]:
    """The ``fields=`` column names: each named once (``_`` skips a column and may repeat), none empty."""
    fields = list_option(uri, "fields", ())
    named = [name.lower() for name in fields if name != "_"]
    if "" in named or len(set(named)) != len(named):
        raise ConfigError(f"fields={uri.option('fields')!r} in {uri.text!r}: name each column once (_ skips one)")
    return fields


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
    the number as it is (already seconds, e.g. since the start of the run). Raises ValueError for text that
    is not a number."""
    stamp = stamp_from_name(text)
    return float(text) if stamp is None else stamp


def stamp_column(values: list[str], lines: list[int], path: Path) -> np.ndarray:
    """Seconds of a column of stamp texts (`parse_stamp`); a non-numeric one is an error naming its line."""
    stamps = []
    for text, line in zip(values, lines, strict=True):
        try:
            stamps.append(parse_stamp(text))
        except ValueError:
            raise FileFormatError(f"line {line}: stamp {text!r} is not a number", path=path) from None
    return np.asarray(stamps, dtype=np.float64)


def read_stamp_file(path: Path) -> np.ndarray:
    """One stamp a line: seconds, or KITTI raw's ``2011-09-26 13:02:25.964389445`` (UTC, nanoseconds), the
    format told by the first line. Non-numeric, non-finite, equal or decreasing stamps are errors naming
    their line (`check_stamps`)."""
    lines = numbered_lines(read_text(path, "stamp file"))
    if not lines:
        return np.zeros(0)
    if is_number(lines[0][1]):
        stamps = []
        for number, text in lines:
            try:
                stamps.append(float(text))
            except ValueError:
                raise FileFormatError(f"line {number}: {text!r} is not a stamp in seconds", path=path) from None
        values = np.asarray(stamps, dtype=np.float64)
    else:
        nanoseconds = []
        for number, text in lines:
            try:
                nanoseconds.append(np.datetime64(text.replace(" ", "T"), "ns").astype(np.int64))
            except ValueError:
                raise FileFormatError(f"line {number}: {text!r} is neither seconds nor a date", path=path) from None
        stamp_ns = np.asarray(nanoseconds, dtype=np.int64)
        # Whole seconds and the fraction apart, so that the float64 result keeps its microseconds.
        values = (stamp_ns // 10**9).astype(np.float64) + (stamp_ns % 10**9) * 1e-9
    return check_stamps(values, path, lambda k: f"line {lines[k][0]}")


def name_stamps_checked(stamps: np.ndarray, files: list[Path]) -> np.ndarray:
    """`check_stamps` of stamps read off file names: the error names the frame and its file."""
    return check_stamps(stamps, files[0].parent, lambda k: f"frame {k} ({files[k].name})")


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


#: numpy dtype kinds that are not real numbers, as a user would name them.
_NOT_NUMBERS = {
    "b": "true/false",
    "c": "complex",
    "U": "text",
    "S": "byte-string",
    "O": "Python object",
    "M": "date",
    "m": "time-span",
    "V": "raw-byte",
}


def real_values(name: str, values: np.ndarray, source: str | PathLike[str], index: int) -> np.ndarray:
    """``values`` when they are real numbers (integers or floats); complex, text, boolean, date or object
    values are a `FileFormatError` naming the field (numpy would drop an imaginary part or parse text)."""
    values = np.asarray(values)
    if values.dtype.kind not in "iuf":
        kind = _NOT_NUMBERS.get(values.dtype.kind, str(values.dtype))
        raise FileFormatError(
            f"field {name!r} holds {kind} values ({values.dtype}), expected real numbers", path=source, frame=index
        )
    return values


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
    """Build a frame from named per-point arrays (names as in the module docstring; case-insensitive).
    The fields used must hold real numbers (`real_values`), one per point."""
    picked = {axis: _pick(fields, (axis,)) for axis in "xyz"}
    if any(column is None for column in picked.values()):
        raise DataError(f"point fields {sorted(fields)} lack one of x, y, z", path=source, frame=index)
    picked |= {
        "intensity": _pick(fields, INTENSITY_NAMES),
        "time": _pick(fields, TIME_NAMES),
        "ring": _pick(fields, RING_NAMES),
    }
    checked = {
        name: None if column is None else real_values(name, column, source, index) for name, column in picked.items()
    }
    with np.errstate(invalid="ignore"):  # a float32 signalling NaN warns on the cast; make_frame counts it
        points = np.column_stack([checked[axis].astype(np.float64) for axis in "xyz"])
    times = checked["time"]
    return make_frame(
        points,
        checked["intensity"],
        None if times is None else times_to_seconds(times, time_unit),
        stamp=stamp,
        gt_pose=gt_pose,
        index=index,
        ring=checked["ring"],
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


class CsvTable(NamedTuple):
    """A small CSV: the lower-cased header (None without one), the rows of strings and their line numbers."""

    header: list[str] | None
    rows: list[list[str]]
    lines: list[int]


def read_csv_table(path: Path) -> CsvTable:
    """A small CSV; commas or whitespace separate values, and a first line that is not all numbers is the
    header. Blank lines and ``#`` comments are skipped."""
    path = Path(path)
    if not path.is_file():
        raise DataError("CSV file does not exist", path=path)
    lines = numbered_lines(read_text(path, "CSV file"))
    if not lines:
        raise FileFormatError("CSV file is empty", path=path)
    split = (lambda line: [v.strip() for v in line.split(",")]) if "," in lines[0][1] else str.split
    rows = [split(line) for _, line in lines]
    numbers = [number for number, _ in lines]
    header = None
    if not all(is_number(v) for v in rows[0]):
        header, rows, numbers = [name.lower() for name in rows[0]], rows[1:], numbers[1:]
    width = len(header) if header else len(rows[0]) if rows else 0
    for number, row in zip(numbers, rows, strict=True):
        if len(row) != width:
            raise FileFormatError(f"line {number} has {len(row)} values, expected {width}", path=path)
    return CsvTable(header, rows, numbers)


def is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def numeric_columns(rows: list[list[str]], lines: list[int], path: Path) -> np.ndarray:
    """The rows as a float64 table (NaN and infinity allowed); a non-numeric value is an error naming its line."""
    try:
        table = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
    except ValueError:
        for row, line in zip(rows, lines, strict=True):
            bad = next((v for v in row if not is_number(v)), None)
            if bad is not None:
                raise FileFormatError(f"line {line}: {bad!r} is not a number", path=path) from None
        raise
    return table


def column_index(header: list[str] | None, name: str, path: Path) -> int:
    """Position of a column given by header name or by number."""
    if name.isdigit():
        return int(name)
    if header is None or name.lower() not in header:
        raise FileFormatError(f"no column {name!r} (columns: {header})", path=path)
    return header.index(name.lower())
