"""Reading flat binary point records (KITTI, USyd and Oxford ``.bin`` files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odometry.base.errors import DataError, FileFormatError
from odometry.base.files import reading


def read_float_records(path: Path, dtype: type[np.floating], fields: int) -> np.ndarray:
    """Read ``path`` as rows of ``fields`` values of ``dtype``; a size that is not a whole number of
    records is reported as a truncated file rather than silently reshaped."""
    path = Path(path)
    if path.is_dir():
        raise DataError("scan file is a folder, not a file", path=path)
    if not path.is_file():
        raise DataError("scan file does not exist", path=path)
    record = np.dtype(dtype).itemsize * fields
    size = path.stat().st_size
    if size % record:
        raise FileFormatError(
            f"size {size} bytes is not a multiple of the {record}-byte record "
            f"({fields} x {np.dtype(dtype).name}): truncated or wrong format",
            path=path,
        )
    with reading(path, "scan file"):
        return np.fromfile(path, dtype=dtype).reshape(-1, fields)
