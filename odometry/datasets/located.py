"""Scans with GPS-like positions and no orientation: a folder of ``<timestamp>.bin`` files beside a CSV of
``timestamp,northing,easting`` (the PointNetVLAD / MinkLoc3D-SI layout shared by Oxford and USyd).

The CSV row order is the frame order, so its timestamps must strictly increase (an equal or earlier one is
an error naming its line); each row's file is ``<timestamp>.bin`` (matched by the timestamp
text, or by value when the CSV writes it differently, e.g. ``1.5e15``). Files the CSV does not list are
ignored, as the benchmark's own loaders do. Positions must be finite; they are (northing, easting, 0): the
order of the benchmark pickles' ``position`` and of their KD-trees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odometry.base.errors import DataError, FileFormatError
from odometry.base.pose_files import check_stamps
from odometry.base.sensors import SensorProfile
from odometry.datasets.binary import read_float_records
from odometry.datasets.common import (
    column_index,
    is_number,
    numeric_columns,
    read_csv_table,
    stamp_column,
)
from odometry.frame import FileSequence, Frame, NonFinitePolicy, make_frame


def read_locations(csv_path: Path, scan_dir: Path) -> tuple[list[Path], np.ndarray, np.ndarray]:
    """(scan files, stamps in seconds, positions (M, 3)) of a ``timestamp,northing,easting`` CSV."""
    header, rows, lines = read_csv_table(csv_path)
    if not rows:
        raise FileFormatError("location CSV has no row", path=csv_path)
    names = ("timestamp", "northing", "easting")
    columns = [column_index(header, name, csv_path) for name in names] if header else [0, 1, 2]
    if max(columns) >= len(rows[0]):
        raise FileFormatError(f"no column {max(columns)}: the rows hold {len(rows[0])} values", path=csv_path)
    values = numeric_columns([[row[c] for c in columns[1:]] for row in rows], lines, csv_path)
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if len(bad):
        raise FileFormatError(f"line {lines[bad[0]]}: the position is NaN or infinite", path=csv_path)
    texts = [row[columns[0]] for row in rows]
    stamps = check_stamps(stamp_column(texts, lines, csv_path), csv_path, lambda k: f"line {lines[k]}")
    by_value = {float(p.stem): p for p in scan_dir.glob("*.bin") if is_number(p.stem)}
    files = []
    for text in texts:
        path = scan_dir / f"{text}.bin"
        if not path.is_file():
            path = by_value.get(float(text)) if is_number(text) else None
        if path is None:
            raise DataError(f"the scan of CSV timestamp {text} is missing from {scan_dir}", path=csv_path)
        files.append(path)
    positions = np.column_stack([values, np.zeros(len(values))])
    return files, stamps, positions


class LocatedScanSequence(FileSequence):
    """Flat binary float records (x, y, z[, intensity]) with a position per scan and no ground-truth pose."""

    def __init__(
        self,
        files: list[Path],
        stamps: np.ndarray,
        positions: np.ndarray,
        sensor: SensorProfile,
        name: str,
        dtype: type[np.floating],
        columns: int,
        nonfinite: NonFinitePolicy = "drop",
    ):
        if columns not in (3, 4):
            raise DataError(f"{columns} columns per point: expected 3 (x,y,z) or 4 (x,y,z,intensity)")
        self.files = files
        self._stamps = stamps
        self._positions = positions
        self.sensor = sensor
        self.name = name
        self.dtype = dtype
        self.columns = columns
        self.nonfinite = nonfinite

    def _load(self, index: int) -> Frame:
        path = self.files[index]
        records = read_float_records(path, self.dtype, self.columns)
        return make_frame(
            records[:, :3],
            records[:, 3] if self.columns == 4 else None,
            stamp=self._stamps[index],
            index=index,
            source=path,
            nonfinite=self.nonfinite,
        )
