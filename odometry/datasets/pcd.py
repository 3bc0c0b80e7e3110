"""Point Cloud Library ``.pcd`` files (version 0.7): ``DATA ascii``, ``binary`` and ``binary_compressed``.

Field types follow the PCD spec: ``F`` with size 4 or 8, ``I``/``U`` with size 1, 2, 4 or 8; anything else
is a `FileFormatError` naming the file and the field. ``binary_compressed`` data is one LZF block
(``uint32`` compressed size, ``uint32`` uncompressed size, then the stream) holding the fields column by
column, as PCL writes it. ``VIEWPOINT`` is read but not applied (PCL itself ignores it when loading).

The header is checked as PCL checks it, before any data is decoded: ``POINTS`` must equal ``WIDTH`` x
``HEIGHT`` (none negative), every ``COUNT`` is at least 1, field names are distinct (but PCL's ``_`` padding),
and the data must hold exactly ``POINTS`` points: more data than that is an error too, not a scan read in part.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from odometry.base.errors import DataError, FileFormatError
from odometry.base.files import read_bytes
from odometry.datasets.common import structured_to_fields

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8"} | {
    (kind, size): f"{'i' if kind == 'I' else 'u'}{size}" for kind in "IU" for size in (1, 2, 4, 8)
}


@dataclass
class PcdHeader:
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    points: int
    data: str
    data_offset: int

    def dtype(self, path: Path) -> np.dtype:
        columns = []
        for name, kind, size, count in zip(self.fields, self.types, self.sizes, self.counts, strict=True):
            code = _PCD_TYPES.get((kind, size))
            if code is None:
                raise FileFormatError(f"field {name!r} has unsupported TYPE {kind} SIZE {size}", path=path)
            columns.append((name, "<" + code, (count,)) if count > 1 else (name, "<" + code))
        # PCL pads with fields named "_"; numpy needs distinct names.
        names = [f"_pad{i}" if column[0] == "_" else column[0] for i, column in enumerate(columns)]
        return np.dtype([(name, *column[1:]) for name, column in zip(names, columns, strict=True)])


def parse_pcd_header(raw: bytes, path: Path) -> PcdHeader:
    values: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise FileFormatError("PCD header has no DATA line", path=path)
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        values[key.upper()] = rest
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in values:
            raise FileFormatError(f"PCD header has no {key} line", path=path)
    fields = values["FIELDS"]
    counts = values.get("COUNT", ["1"] * len(fields))
    if not len(fields) == len(values["SIZE"]) == len(values["TYPE"]) == len(counts):
        raise FileFormatError("PCD header FIELDS, SIZE, TYPE and COUNT have different lengths", path=path)
    repeated = sorted({name for name in fields if name != "_" and fields.count(name) > 1})
    if repeated:
        raise FileFormatError(f"PCD header names field(s) {', '.join(repeated)} more than once", path=path)
    try:
        sizes = [int(v) for v in values["SIZE"]]
        counts_int = [int(v) for v in counts]
        width = int(values.get("WIDTH", ["0"])[0])
        height = int(values.get("HEIGHT", ["1"])[0])
        points = int(values["POINTS"][0]) if "POINTS" in values else width * height
    except (ValueError, IndexError) as err:
        raise FileFormatError(f"PCD header has a malformed number: {err}", path=path) from None
    if min(counts_int, default=1) < 1:
        raise FileFormatError(f"PCD header COUNT {' '.join(counts)}: every field needs at least 1 value", path=path)
    if width < 0 or height < 0 or points < 0:
        raise FileFormatError(f"PCD header WIDTH {width}, HEIGHT {height}, POINTS {points}: negative", path=path)
    if points != width * height:
        raise FileFormatError(f"PCD header POINTS {points} is not WIDTH {width} x HEIGHT {height}", path=path)
    data = values["DATA"][0].lower() if values["DATA"] else ""
    return PcdHeader(fields, sizes, [t.upper() for t in values["TYPE"]], counts_int, points, data, offset)


def lzf_decompress(data: bytes, expected_size: int, path: Path | None = None) -> bytes:
    """Decode a liblzf stream (the compression PCL's ``binary_compressed`` uses); a stream that does not
    decode to exactly ``expected_size`` bytes is a `FileFormatError` (decoding stops once it overshoots)."""
    out = bytearray()
    ip, end = 0, len(data)
    while ip < end and len(out) <= expected_size:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > end:
                raise FileFormatError("LZF literal run past the end of the data", path=path)
            out += data[ip : ip + length]
            ip += length
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= end:
                raise FileFormatError("LZF back reference length past the end of the data", path=path)
            length += data[ip]
            ip += 1
        if ip >= end:
            raise FileFormatError("LZF back reference past the end of the data", path=path)
        distance = ((ctrl & 0x1F) << 8) + data[ip] + 1
        ip += 1
        length += 2
        start = len(out) - distance
        if start < 0:
            raise FileFormatError("LZF back reference before the start of the data", path=path)
        if distance >= length:
            out += out[start : start + length]
        else:  # overlapping copy: the last `distance` bytes repeat
            pattern = bytes(out[start:])
            out += (pattern * (length // distance + 1))[:length]
    if len(out) != expected_size:
        more = "more than " if ip < end else ""
        raise FileFormatError(f"LZF data decodes to {more}{len(out)} bytes, header says {expected_size}", path=path)
    return bytes(out)


def read_pcd(path: Path) -> dict[str, np.ndarray]:
    """Named per-point arrays of a PCD file."""
    path = Path(path)
    if not path.is_file():
        raise DataError("scan file does not exist", path=path)
    raw = read_bytes(path, "scan file")
    header = parse_pcd_header(raw, path)
    dtype = header.dtype(path)
    body = raw[header.data_offset :]
    if header.data == "ascii":
        return _read_ascii(body, header, dtype, path)
    if header.data == "binary":
        need = header.points * dtype.itemsize
        # Fewer bytes than one more point may follow (a trailing newline); more is a header that undercounts.
        if not need <= len(body) < need + max(dtype.itemsize, 1):
            held = f"{len(body) // dtype.itemsize} points" if dtype.itemsize else f"{len(body)} bytes"
            raise FileFormatError(
                f"binary data holds {len(body)} bytes ({held}), {header.points} points need {need}", path=path
            )
        return structured_to_fields(np.frombuffer(body, dtype=dtype, count=header.points))
    if header.data == "binary_compressed":
        return _read_compressed(body, header, dtype, path)
    raise FileFormatError(
        f"unsupported PCD DATA {header.data!r} (expected ascii, binary, binary_compressed)", path=path
    )


def _read_ascii(body: bytes, header: PcdHeader, dtype: np.dtype, path: Path) -> dict[str, np.ndarray]:
    per_point = sum(header.counts)
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError as err:
        raise FileFormatError(f"ASCII data is not numeric: {err}", path=path) from None
    if len(values) != header.points * per_point:
        need = header.points * per_point
        raise FileFormatError(f"ASCII data holds {len(values)} values, {header.points} points need {need}", path=path)
    table = values.reshape(header.points, per_point)
    out, column = {}, 0
    for name, count in zip(dtype.names, header.counts, strict=True):
        out[name] = table[:, column].astype(dtype[name].base)
        column += count
    return out


def _read_compressed(body: bytes, header: PcdHeader, dtype: np.dtype, path: Path) -> dict[str, np.ndarray]:
    if len(body) < 8:
        raise FileFormatError("binary_compressed data has no size words", path=path)
    compressed, uncompressed = struct.unpack("<II", body[:8])
    if len(body) < 8 + compressed:
        raise FileFormatError(
            f"binary_compressed data holds {len(body) - 8} bytes, header says {compressed}", path=path
        )
    need = header.points * dtype.itemsize
    if uncompressed != need:
        raise FileFormatError(f"uncompressed size {uncompressed} bytes, {header.points} points need {need}", path=path)
    data = lzf_decompress(body[8 : 8 + compressed], uncompressed, path)
    out, offset = {}, 0
    for name in dtype.names:
        field = dtype[name]
        count = header.points * int(np.prod(field.shape, dtype=int))
        column = np.frombuffer(data, dtype=field.base, count=count, offset=offset)
        offset += column.nbytes
        out[name] = column.reshape(header.points, -1)[:, 0]
    return out
