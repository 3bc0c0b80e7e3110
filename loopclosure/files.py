"""Reading the text files a user hands over (trajectories, stamps, CSVs, calibration, configs).

A binary file given where text is expected, or text in another encoding, is a `FileFormatError` that names the
file and the line, instead of a ``UnicodeDecodeError`` from deep inside a parser. A leaf module (errors only).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from loopclosure.errors import DataError, FileFormatError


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
