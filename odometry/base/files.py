"""Files in and out: reading the text files a user hands over, writing outputs atomically, and JSON.

Reading (trajectories, stamps, CSVs, calibration, configs): a binary file given where text is expected, or text
in another encoding, is a `FileFormatError` that names the file and the line, instead of a
``UnicodeDecodeError`` from deep inside a parser.

Writing: atomically (temporary file, then rename), so an interrupted run never leaves a half-written output
(either the old file or the new one exists); JSON strictly (`write_json`).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from odometry.base.errors import DataError, FileFormatError, OutputFolderError


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w") -> Iterator:
    """Write to a temporary file beside ``path`` and rename it into place when the block succeeds.

    An interrupted run never leaves a half-written output: either the old file or the new one exists (a
    process killed outright may leave the temporary ``.NAME.*.tmp``, which the next run in that folder
    removes). A write that fails (no room, read-only, a folder where the file should be) is an
    `OutputFolderError` naming ``path``.
    """
    path = Path(path)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    # mkstemp creates 0600 files; outputs get the permissions of an ordinary open() under the user's umask.
    umask = os.umask(0)
    os.umask(umask)
    try:
        with writing(path):
            os.chmod(tmp, 0o666 & ~umask)
            with os.fdopen(fd, mode) as handle:
                yield handle
            os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def writing(path: str | os.PathLike[str], what: str = "file") -> Iterator[None]:
    """Turn the `OSError` of writing ``path`` into an `OutputFolderError` naming it."""
    try:
        yield
    except OutputFolderError:
        raise
    except IsADirectoryError:
        raise OutputFolderError(f"cannot write the {what}: a folder of that name is in the way", path=path) from None
    except OSError as err:
        raise OutputFolderError(f"cannot write the {what}: {err.strerror or err}", path=path) from None


def check_room(
    folder: str | os.PathLike[str],
    needed_bytes: int,
    what: str = "the run's outputs",
    keep_free_bytes: int = 0,
    advice: str = "",
) -> None:
    """Room for ``needed_bytes`` more of ``what`` on the disk of ``folder`` (or of its nearest existing parent),
    with ``keep_free_bytes`` left free after them, checked before the work that writes them: else an
    `OutputFolderError` naming ``folder``, the sizes and the ``advice``."""
    probe = Path(folder)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free >= needed_bytes + keep_free_bytes:
        return
    message = f"{what} need about {_size(needed_bytes)} and the disk has {_size(free)} free"
    if keep_free_bytes:
        message += f", of which {_size(keep_free_bytes)} are to stay free"
    raise OutputFolderError(message + (f": {advice}" if advice else ""), path=folder)


def _size(count: int) -> str:
    """MB below a GB; GB of 2^30 bytes above (as ``df -h`` counts them, and the configs' sizes in GB)."""
    return f"{count / 1e6:.1f} MB" if count < 2**30 else f"{count / 2**30:.1f} GB"


def write_json(path: str | os.PathLike[str], data, sort_keys: bool = False, indent: int | None = 2) -> None:
    """Write ``data`` as strict JSON, atomically (see `jsonable` for what is converted); ``indent=None`` writes
    one line (large arrays)."""
    with atomic_write(path) as handle:
        json.dump(jsonable(data), handle, indent=indent, allow_nan=False, sort_keys=sort_keys)
        handle.write("\n")


def jsonable(value):
    """``value`` with NaN/inf as None (JSON has no NaN), numpy scalars and arrays as Python numbers and lists,
    tuples as lists and dict keys as strings."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def decode_text(raw: bytes, path: str | os.PathLike[str], what: str = "file") -> str:
    """``raw`` as UTF-8 text (a leading byte-order mark dropped); NUL bytes or invalid UTF-8 are a
    `FileFormatError` naming ``path`` and the line."""
    nul = raw.find(b"\0")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        raise FileFormatError(f"{what} is binary, not text (a NUL byte on line {line})", path=path)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise FileFormatError(
            f"{what} is not UTF-8 text (byte 0x{raw[err.start]:02x} on line {line}): binary or another encoding",
            path=path,
        ) from None


@contextmanager
def reading(path: str | os.PathLike[str], what: str = "file") -> Iterator[None]:
    """Turn the `OSError` of reading ``path`` (missing, a folder, no permission, an I/O error) into a
    `DataError` naming it."""
    try:
        yield
    except FileNotFoundError:
        raise DataError(f"{what} does not exist", path=path) from None
    except IsADirectoryError:
        raise DataError(f"{what} is a folder, not a file", path=path) from None
    except OSError as err:
        raise DataError(f"cannot read the {what}: {err.strerror or err}", path=path) from None


def read_bytes(path: str | os.PathLike[str], what: str = "file") -> bytes:
    """The bytes of ``path``; a file that cannot be read is a `DataError` naming it (see `reading`)."""
    with reading(path, what):
        return Path(path).read_bytes()


def read_text(path: str | os.PathLike[str], what: str = "file") -> str:
    """The text of ``path`` (see `decode_text`); a file that cannot be read is a `DataError` naming it."""
    return decode_text(read_bytes(path, what), path, what)


def numbered_lines(text: str) -> list[tuple[int, str]]:
    """(1-based line number, stripped line) of the lines that hold data: blank lines and ``#`` comments
    are left out, so errors can still name the line of the file."""
    lines = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            lines.append((number, stripped))
    return lines
