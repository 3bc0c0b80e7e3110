"""A folder of scan files, one sweep per file: ``.pcd``, ``.ply``, ``.bin``, ``.npy`` or ``.npz``.

URI: ``folder:PATH?key=value...`` (a bare path with no scheme lands here too). Options:

- ``ext=pcd``: which extension to read when the folder mixes several (otherwise an error says so).
- ``fields=x,y,z,intensity``: column names of headerless tables: ``.bin`` records (default
  ``x,y,z,intensity``, KITTI's layout) and plain 2-D ``.npy``/``.npz`` arrays (default ``x,y,z`` for 3
  columns, ``x,y,z,intensity`` for 4). Names follow `odometry.datasets.common`; ``_`` skips a column.
- ``dtype=float32|float64``: ``.bin`` value type (default float32).
- ``poses=FILE`` and ``poses_format=auto|kitti|tum``: ground truth, one pose per scan (a different count is a
  `PoseMismatchError`); TUM stamps become the frame stamps.
- ``sensor=generic``, ``nonfinite=drop|raise``, ``time_unit=auto|s|ms|us|ns``.

Files are sorted by number when every name is a number, otherwise by name. Frame stamps come from the TUM
poses, else from names that are epoch stamps (``1326652795280148.pcd``), else from ``times.txt`` in the
folder or KITTI raw's ``timestamps.txt`` (dates) in it or its parent, else from the index and sensor rate.
Stamps must strictly increase in file order: an equal or earlier one is an error naming its line or file.
``.npz`` files hold either ``points`` (N, 3|4) plus optional per-point arrays (``intensity``, ``time``,
``ring``...), or one array per named field.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from odometry.base.errors import ConfigError, DataError, FileFormatError, PoseMismatchError
from odometry.base.pose_files import read_trajectory
from odometry.base.sensors import SensorProfile
from odometry.datasets import SequenceURI
from odometry.datasets.binary import read_float_records
from odometry.datasets.common import (
    fields_option,
    frame_from_fields,
    name_stamps_checked,
    nonfinite_option,
    read_stamp_file,
    sensor_option,
    sort_by_name,
    stamp_from_name,
    structured_to_fields,
    time_unit_option,
)
from odometry.datasets.npy import load_npy, load_npz
from odometry.datasets.pcd import read_pcd
from odometry.datasets.ply import read_ply
from odometry.frame import FileSequence, Frame, NonFinitePolicy

_DTYPES = {"float32": np.float32, "float64": np.float64}

OPTIONS = frozenset({"ext", "fields", "dtype", "poses", "poses_format", "sensor", "nonfinite", "time_unit"})


@dataclass(frozen=True)
class TableLayout:
    """How to name the columns of a headerless table (``fields``; ``dtype`` for ``.bin``)."""

    fields: tuple[str, ...] | None = None
    dtype: type[np.floating] = np.float32


def columns_to_fields(table: np.ndarray, names: tuple[str, ...], path: Path) -> dict[str, np.ndarray]:
    if table.ndim != 2 or table.shape[1] != len(names):
        raise FileFormatError(f"array of shape {table.shape} does not match fields {','.join(names)}", path=path)
    return {name: table[:, k] for k, name in enumerate(names) if name != "_"}


def _default_names(columns: int, path: Path) -> tuple[str, ...]:
    if columns == 3:
        return ("x", "y", "z")
    if columns == 4:
        return ("x", "y", "z", "intensity")
    raise FileFormatError(f"{columns}-column array: name the columns with the fields= option", path=path)


def read_bin(path: Path, layout: TableLayout) -> dict[str, np.ndarray]:
    names = layout.fields or ("x", "y", "z", "intensity")
    return columns_to_fields(read_float_records(path, layout.dtype, len(names)), names, path)


def _array_fields(array: np.ndarray, layout: TableLayout, path: Path) -> dict[str, np.ndarray]:
    if array.dtype.names:
        return structured_to_fields(array)
    if array.ndim != 2:
        raise FileFormatError(f"expected an (N, C) array, got shape {array.shape}", path=path)
    return columns_to_fields(array, layout.fields or _default_names(array.shape[1], path), path)


def read_npy(path: Path, layout: TableLayout) -> dict[str, np.ndarray]:
    return _array_fields(load_npy(path), layout, path)


def read_npz(path: Path, layout: TableLayout) -> dict[str, np.ndarray]:
    arrays = load_npz(path)
    if "points" not in arrays:
        return arrays
    fields = _array_fields(arrays.pop("points"), layout, path)
    both = sorted(set(fields) & set(arrays))
    if both:
        raise FileFormatError(f"'points' and array(s) {', '.join(both)} both give field(s) {both}", path=path)
    return fields | arrays


SCAN_READERS: dict[str, Callable[[Path, TableLayout], dict[str, np.ndarray]]] = {
    ".pcd": lambda path, _: read_pcd(path),
    ".ply": lambda path, _: read_ply(path),
    ".bin": read_bin,
    ".npy": read_npy,
    ".npz": read_npz,
}


def list_scans(folder: Path, ext: str | None) -> list[Path]:
    if not folder.is_dir():
        raise DataError("scan folder does not exist", path=folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_READERS]
    if ext is not None:
        suffix = "." + ext.lower().lstrip(".")
        if suffix not in SCAN_READERS:
            raise ConfigError(f"ext={ext!r}: supported are {', '.join(sorted(SCAN_READERS))}", path=folder)
        files = [p for p in files if p.suffix.lower() == suffix]
    if not files:
        raise DataError(f"no scan file ({', '.join(sorted(SCAN_READERS))}) in the folder", path=folder)
    suffixes = sorted({p.suffix.lower() for p in files})
    if len(suffixes) > 1:
        raise ConfigError(f"folder mixes {', '.join(suffixes)} files: pick one with ext=", path=folder)
    return sort_by_name(files)


def scan_stamps(files: list[Path], folder: Path, rate_hz: float) -> np.ndarray:
    from_names = [stamp_from_name(p.stem) for p in files]
    if all(stamp is not None for stamp in from_names):
        return name_stamps_checked(np.asarray(from_names, dtype=np.float64), files)
    # times.txt (KITTI odometry) beside the scans; timestamps.txt (KITTI raw) there or one folder up.
    candidates = [folder / "times.txt", folder / "timestamps.txt", folder.parent / "timestamps.txt"]
    stamp_file = next((p for p in candidates if p.is_file()), None)
    if stamp_file is not None:
        stamps = read_stamp_file(stamp_file)
        if len(stamps) != len(files):
            raise PoseMismatchError(f"{len(stamps)} stamps for {len(files)} scans", path=stamp_file)
        return stamps
    return np.arange(len(files), dtype=np.float64) / rate_hz


class FolderSequence(FileSequence):
    def __init__(
        self,
        folder: Path,
        files: list[Path],
        sensor: SensorProfile,
        layout: TableLayout,
        stamps: np.ndarray,
        gt_poses: np.ndarray | None = None,
        nonfinite: NonFinitePolicy = "drop",
        time_unit: str = "auto",
    ):
        self.folder = folder
        self.name = folder.name
        self.files = files
        self.sensor = sensor
        self.layout = layout
        self._stamps = stamps
        self._gt = gt_poses
        self.nonfinite = nonfinite
        self.time_unit = time_unit

    def _load(self, index: int) -> Frame:
        path = self.files[index]
        fields = SCAN_READERS[path.suffix.lower()](path, self.layout)
        return frame_from_fields(
            fields,
            source=path,
            index=index,
            stamp=self._stamps[index],
            gt_pose=None if self._gt is None else self._gt[index],
            nonfinite=self.nonfinite,
            time_unit=self.time_unit,
        )


def read_poses_for(path: Path, count: int, fmt: str) -> tuple[np.ndarray | None, np.ndarray]:
    """(stamps or None, poses) of a trajectory file that must hold exactly ``count`` poses."""
    stamps, poses = read_trajectory(path, fmt)
    if len(poses) != count:
        raise PoseMismatchError(f"{len(poses)} poses for {count} scans", path=path)
    return stamps, poses


def open_folder(uri: SequenceURI) -> FolderSequence:
    folder = Path(uri.path).expanduser()
    files = list_scans(folder, uri.option("ext"))
    sensor = sensor_option(uri, "generic")
    dtype_name = uri.option("dtype", "float32")
    if dtype_name not in _DTYPES:
        raise ConfigError(f"dtype={dtype_name!r} in {uri.text!r}: expected float32 or float64")
    fields = fields_option(uri)
    layout = TableLayout(fields=fields or None, dtype=_DTYPES[dtype_name])
    gt, stamps = None, None
    poses_file = uri.option("poses")
    if poses_file:
        stamps, gt = read_poses_for(Path(poses_file).expanduser(), len(files), uri.option("poses_format", "auto"))
    if stamps is None:
        stamps = scan_stamps(files, folder, sensor.rate_hz)
    return FolderSequence(folder, files, sensor, layout, stamps, gt, nonfinite_option(uri), time_unit_option(uri))
