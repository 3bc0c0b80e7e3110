"""Stanford ``.ply`` point clouds: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``.

Only the ``vertex`` element is read, with all its scalar properties by name (so ``intensity`` and
per-point ``time`` survive, which mesh libraries tend to drop). Elements before ``vertex`` are skipped;
they must have scalar properties only in the binary formats (a list there has no fixed size to skip).
Element counts must not be negative and property names not repeat. When nothing of unknown size follows
the vertices, the file must end with them: more vertex data than ``element vertex N`` says is an error,
not a scan read in part.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from odometry.base.errors import DataError, FileFormatError
from odometry.base.files import read_bytes
from odometry.datasets.common import structured_to_fields

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str]] = field(default_factory=list)  # (name, numpy code)
    has_list: bool = False

    def dtype(self, byte_order: str) -> np.dtype:
        return np.dtype([(name, byte_order + code) for name, code in self.properties])


def parse_ply_header(raw: bytes, path: Path) -> tuple[str, list[PlyElement], int]:
    """(format, elements, byte offset of the body)."""
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise FileFormatError("not a PLY file (no 'ply' magic or no end_header)", path=path)
    body = raw.find(b"\n", end) + 1
    fmt, elements = None, []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in {"comment", "obj_info"}:
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
            if fmt not in _FORMATS:
                raise FileFormatError(f"unsupported PLY format {fmt!r}", path=path)
        elif words[0] == "element":
            try:
                elements.append(PlyElement(words[1], int(words[2])))
            except (IndexError, ValueError):
                raise FileFormatError(f"malformed PLY line {line!r}", path=path) from None
            if elements[-1].count < 0:
                raise FileFormatError(f"element {words[1]!r} has a negative count {words[2]}", path=path)
        elif words[0] == "property":
            if not elements:
                raise FileFormatError("PLY property before any element", path=path)
            if len(words) >= 2 and words[1] == "list":
                elements[-1].has_list = True
                continue
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise FileFormatError(f"property {line!r} of element {elements[-1].name!r} is unsupported", path=path)
            if any(words[2] == name for name, _ in elements[-1].properties):
                raise FileFormatError(f"element {elements[-1].name!r} has property {words[2]!r} twice", path=path)
            elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
    if fmt is None:
        raise FileFormatError("PLY header has no format line", path=path)
    return fmt, elements, body


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """Named per-vertex arrays of a PLY file."""
    path = Path(path)
    if not path.is_file():
        raise DataError("scan file does not exist", path=path)
    raw = read_bytes(path, "scan file")
    fmt, elements, offset = parse_ply_header(raw, path)
    names = [element.name for element in elements]
    if "vertex" not in names:
        raise FileFormatError("PLY file has no vertex element", path=path)
    position = names.index("vertex")
    vertex = elements[position]
    if vertex.has_list:
        raise FileFormatError("PLY vertex element has a list property", path=path)
    if not vertex.properties:
        raise FileFormatError("PLY vertex element has no property", path=path)
    if fmt == "ascii":
        return _read_ascii(raw[offset:], elements[:position], vertex, path, last=position == len(elements) - 1)
    byte_order = _FORMATS[fmt]
    for element in elements[:position]:
        if element.has_list:
            raise FileFormatError(f"cannot skip element {element.name!r} with a list property", path=path)
        offset += element.count * element.dtype(byte_order).itemsize
    if offset > len(raw):
        raise FileFormatError(f"the elements before vertex need {offset} bytes, the file holds {len(raw)}", path=path)
    dtype = vertex.dtype(byte_order)
    need = vertex.count * dtype.itemsize
    if len(raw) - offset < need:
        raise FileFormatError(f"vertex data holds {len(raw) - offset} bytes, {vertex.count} need {need}", path=path)
    after = elements[position + 1 :]
    if not any(element.has_list for element in after):
        rest = len(raw) - offset - need - sum(e.count * e.dtype(byte_order).itemsize for e in after)
        if rest >= dtype.itemsize:
            raise FileFormatError(
                f"the file holds {rest} bytes more than its elements (element vertex {vertex.count}: "
                f"{need} bytes): the header undercounts the vertices",
                path=path,
            )
    array = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=offset)
    return {name: column.astype(column.dtype.newbyteorder("=")) for name, column in structured_to_fields(array).items()}


def _read_ascii(
    body: bytes, before: list[PlyElement], vertex: PlyElement, path: Path, last: bool
) -> dict[str, np.ndarray]:
    lines = body.splitlines()
    skip = sum(element.count for element in before)
    rows = lines[skip : skip + vertex.count]
    if len(rows) != vertex.count:
        raise FileFormatError(f"ASCII PLY holds {len(rows)} vertex lines, header says {vertex.count}", path=path)
    extra = sum(1 for line in lines[skip + vertex.count :] if line.strip())
    if last and extra:
        raise FileFormatError(
            f"ASCII PLY holds {extra} lines after its {vertex.count} vertices: the header undercounts them", path=path
        )
    try:
        table = np.array(b" ".join(rows).split(), dtype=np.float64)
    except ValueError as err:
        raise FileFormatError(f"ASCII vertex data is not numeric: {err}", path=path) from None
    width = len(vertex.properties)
    if len(table) != vertex.count * width:
        raise FileFormatError(
            f"ASCII vertex lines hold {len(table)} values, expected {vertex.count * width}", path=path
        )
    table = table.reshape(vertex.count, width)
    return {name: table[:, k].astype(code) for k, (name, code) in enumerate(vertex.properties)}
