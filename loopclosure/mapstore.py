"""One-file keyframe maps: save what relocalisation and merging need, load it back or fail clearly.

Layout: the magic bytes ``LCMAP\\0\\0\\1``, a little-endian uint32 header length, a UTF-8 JSON header
(``format_version``, ``library_version``, ``payload_bytes``, ``sha256`` of the payload) and the payload, an
``.npz`` archive of plain arrays (no pickles): keyframe ids, frame indices, stamps, travelled distances,
odometry and optimised poses, descriptors, the downsampled clouds (concatenated, with offsets), the accepted
loop constraints, and JSON strings for the config and the descriptor name. Files are written atomically.
A file that is truncated, altered, not a map, or of another format version raises ``MapFileError`` naming it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import zipfile
from pathlib import Path

import numpy as np

from loopclosure import __version__
from loopclosure.errors import MapFileError
from loopclosure.geometry import atomic_write

MAGIC = b"LCMAP\x00\x00\x01"
FORMAT_VERSION = 1


def save_map(path: str | os.PathLike[str], arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` (name -> numpy array, strings as 0-d unicode arrays) as one checksummed map file."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    payload = buffer.getvalue()
    header = json.dumps(
        {
            "format_version": FORMAT_VERSION,
            "library_version": __version__,
            "payload_bytes": len(payload),
            "sha256": hashlib.sha256(payload).hexdigest(),
        }
    ).encode()
    with atomic_write(path, "wb") as handle:
        handle.write(MAGIC + struct.pack("<I", len(header)) + header + payload)


def load_map(path: str | os.PathLike[str]) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, arrays) of a map file written by ``save_map``."""
    path = Path(path)
    if not path.is_file():
        raise MapFileError("map file does not exist", path=path)
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise MapFileError("not a loopclosure map file (bad magic bytes)", path=path)
    start = len(MAGIC) + 4
    if len(data) < start:
        raise MapFileError("map file is truncated inside its header", path=path)
    (header_len,) = struct.unpack("<I", data[len(MAGIC) : start])
    try:
        header = json.loads(data[start : start + header_len].decode())
        expected = int(header["payload_bytes"]), str(header["sha256"]), int(header["format_version"])
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise MapFileError("map file header is corrupted", path=path) from None
    payload_bytes, checksum, version = expected
    if version != FORMAT_VERSION:
        raise MapFileError(
            f"map format version {version} (library {header.get('library_version', '?')}); this library reads "
            f"version {FORMAT_VERSION}",
            path=path,
        )
    payload = data[start + header_len :]
    if len(payload) != payload_bytes:
        raise MapFileError(f"map file is truncated: {len(payload)} of {payload_bytes} payload bytes", path=path)
    if hashlib.sha256(payload).hexdigest() != checksum:
        raise MapFileError("map file is corrupted: SHA-256 checksum mismatch", path=path)
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise MapFileError(f"map payload cannot be read: {err}", path=path) from None
    return header, arrays
