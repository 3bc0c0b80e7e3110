"""numpy ``.npy`` and ``.npz`` scan files, read without trusting them.

Before anything is allocated, each array's header is read and its shape checked against the bytes the file
(or the archive member) holds, so a header claiming 10^10 points is a `FileFormatError`, not a 224 GB
allocation. Arrays of Python objects are never loaded (unpickling them could run code): they are a
`FileFormatError` naming the array. Errors name the file and, in an archive, the array's key.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.lib import format as npy_format

from odometry.base.errors import DataError, FileFormatError, LoopClosureError
from odometry.base.files import reading

# Format 3.0 has the 2.0 layout with a UTF-8 header (only UTF-8 field names need it; numpy reads them then).
_HEADER_READERS = {
    (1, 0): npy_format.read_array_header_1_0,
    (2, 0): npy_format.read_array_header_2_0,
    (3, 0): npy_format.read_array_header_2_0,
}
# What a damaged file raises from inside numpy or zipfile.
_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error)


def _where(key: str | None) -> str:
    return "" if key is None else f"array {key!r}: "


def check_array_header(handle: BinaryIO, available: int, path: Path, key: str | None = None) -> None:
    """Read the ``.npy`` header at ``handle`` and check that the array fits in ``available`` bytes (the size
    of the file or archive member) and holds no Python objects."""
    try:
        version = npy_format.read_magic(handle)
        reader = _HEADER_READERS.get(version)
        if reader is None:
            raise ValueError(f"unknown .npy format version {version}")
        shape, _, dtype = reader(handle)
    except ValueError as err:
        raise FileFormatError(f"{_where(key)}not a numpy array file: {err}", path=path) from None
    if dtype.hasobject:
        raise FileFormatError(
            f"{_where(key)}holds Python objects ({dtype}), which are never loaded: unpickling them could run code",
            path=path,
        )
    need = math.prod(shape) * dtype.itemsize
    left = available - handle.tell()
    if need > left:
        raise FileFormatError(
            f"{_where(key)}header says shape {shape} of {dtype} ({need} bytes), the file holds {max(left, 0)}",
            path=path,
        )


def load_npy(path: Path, what: str = "scan file") -> np.ndarray:
    """The array of a ``.npy`` file (headers checked first, see the module docstring)."""
    _require_file(path, what)
    with reading(path, what), open(path, "rb") as handle:
        check_array_header(handle, path.stat().st_size, path)
    try:
        return np.load(path, allow_pickle=False)
    except _READ_ERRORS as err:
        raise FileFormatError(f"not a readable numpy file: {err}", path=path) from None


def load_npz(path: Path, what: str = "scan file") -> dict[str, np.ndarray]:
    """Every array of a ``.npz`` archive by key (each header checked first, see the module docstring)."""
    _require_file(path, what)
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                with archive.open(info) as member:
                    check_array_header(member, info.file_size, path, info.filename.removesuffix(".npy"))
    except LoopClosureError:
        raise
    except _READ_ERRORS as err:
        raise FileFormatError(f"not a readable .npz archive: {err}", path=path) from None
    arrays = {}
    with np.load(path, allow_pickle=False) as archive:
        for key in archive.files:
            try:
                arrays[key] = archive[key]
            except _READ_ERRORS as err:
                raise FileFormatError(f"{_where(key)}cannot be read: {err}", path=path) from None
    return arrays


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise DataError(f"{what} does not exist", path=path)
