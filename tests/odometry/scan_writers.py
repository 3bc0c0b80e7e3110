"""Writers of the scan formats the readers take, written from the format specs (not from the readers), so
that a round trip checks the reader against an independent encoder."""

from __future__ import annotations

from pathlib import Path

import numpy as np

PCD_TYPES = {"f": "F", "i": "I", "u": "U"}
PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short"}
PLY_TYPES |= {"u4": "uint", "i4": "int"}


def lzf_compress(data: bytes) -> bytes:
    """A greedy liblzf encoder: literal runs of up to 32 bytes, back references of 3..264 bytes within 8 KiB."""
    out, literal, table = bytearray(), bytearray(), {}
    i, n = 0, len(data)

    def flush() -> None:
        for k in range(0, len(literal), 32):
            chunk = literal[k : k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literal.clear()

    while i < n:
        if i + 2 < n:
            key = data[i : i + 3]
            ref = table.get(key)
            table[key] = i
            if ref is not None and i - ref <= 8192:
                length, limit = 3, min(264, n - i)
                while length < limit and data[ref + length] == data[i + length]:
                    length += 1
                flush()
                offset, code = i - ref - 1, length - 2
                if code < 7:
                    out.append((code << 5) | (offset >> 8))
                else:
                    out.extend([(7 << 5) | (offset >> 8), code - 7])
                out.append(offset & 0xFF)
                i += length
                continue
        literal.append(data[i])
        i += 1
    flush()
    return bytes(out)


def write_pcd(path: Path, fields: dict[str, np.ndarray], data: str = "binary") -> None:
    """PCD v0.7 with one scalar per field; ``data`` is ascii, binary or binary_compressed."""
    names = list(fields)
    arrays = [np.asarray(fields[name]) for name in names]
    count = len(arrays[0])
    header = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(a.dtype.itemsize) for a in arrays),
        "TYPE " + " ".join(PCD_TYPES[a.dtype.kind] for a in arrays),
        "COUNT " + " ".join("1" for _ in arrays),
        f"WIDTH {count}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {count}",
        f"DATA {data}",
    ]
    head = ("\n".join(header) + "\n").encode()
    if data == "ascii":
        rows = [" ".join(_ascii(a[k]) for a in arrays) for k in range(count)]
        path.write_bytes(head + ("\n".join(rows) + "\n").encode())
    elif data == "binary":
        record = np.empty(count, dtype=[(f"f{k}", a.dtype.newbyteorder("<")) for k, a in enumerate(arrays)])
        for k, a in enumerate(arrays):
            record[f"f{k}"] = a
        path.write_bytes(head + record.tobytes())
    else:
        raw = b"".join(a.astype(a.dtype.newbyteorder("<")).tobytes() for a in arrays)
        packed = lzf_compress(raw)
        sizes = np.array([len(packed), len(raw)], dtype="<u4").tobytes()
        path.write_bytes(head + sizes + packed)


def _ascii(value: np.generic) -> str:
    if isinstance(value, np.floating):
        return repr(float(value)) if value.dtype == np.float64 else f"{float(value):.9g}"
    return str(int(value))


def write_ply(path: Path, fields: dict[str, np.ndarray], fmt: str = "binary_little_endian", faces: int = 0) -> None:
    """PLY with a vertex element (and ``faces`` triangles after it, to check they are skipped)."""
    names = list(fields)
    arrays = [np.asarray(fields[name]) for name in names]
    count = len(arrays[0])
    header = ["ply", f"format {fmt} 1.0", "comment written by the loopclosure tests", f"element vertex {count}"]
    header += [f"property {PLY_TYPES[a.dtype.str[1:]]} {name}" for name, a in zip(names, arrays, strict=True)]
    if faces:
        header += [f"element face {faces}", "property list uchar int vertex_indices"]
    head = ("\n".join(header) + "\nend_header\n").encode()
    triangles = np.arange(faces * 3).reshape(faces, 3) % max(count, 1)
    if fmt == "ascii":
        rows = [" ".join(_ascii(a[k]) for a in arrays) for k in range(count)]
        rows += ["3 " + " ".join(str(v) for v in tri) for tri in triangles]
        path.write_bytes(head + ("\n".join(rows) + "\n").encode())
        return
    order = "<" if fmt == "binary_little_endian" else ">"
    record = np.empty(count, dtype=[(f"f{k}", a.dtype.newbyteorder(order)) for k, a in enumerate(arrays)])
    for k, a in enumerate(arrays):
        record[f"f{k}"] = a
    face_bytes = b"".join(b"\x03" + tri.astype(order + "i4").tobytes() for tri in triangles)
    path.write_bytes(head + record.tobytes() + face_bytes)


def random_cloud(count: int, seed: int = 0) -> dict[str, np.ndarray]:
    """x, y, z float32, intensity float32, per-point time float64 and ring uint16 (runs of repeats, so LZF
    back references occur)."""
    rng = np.random.default_rng(seed)
    return {
        "x": rng.uniform(-50, 50, count).astype(np.float32),
        "y": rng.uniform(-50, 50, count).astype(np.float32),
        "z": rng.uniform(-3, 10, count).astype(np.float32),
        "intensity": rng.integers(0, 4, count).astype(np.float32),
        "t": np.sort(rng.uniform(0.0, 0.1, count)),
        "ring": (np.arange(count) // 16 % 32).astype(np.uint16),
    }


def velodyne_cloud(seed: int, count: int = 120) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "x": rng.normal(size=count).astype(np.float32) * 10,
        "y": rng.normal(size=count).astype(np.float32) * 10,
        "z": rng.normal(size=count).astype(np.float32),
        "intensity": rng.uniform(0, 255, count).astype(np.float32),
        "ring": rng.integers(0, 32, count).astype(np.uint16),
        "time": np.sort(rng.uniform(0, 0.1, count)).astype(np.float32),
    }


def velodyne_pointcloud2(
    typestore, cloud: dict[str, np.ndarray], stamp_ns: int, bigendian: bool = False, pad_rows: int = 0
):
    """A Velodyne-driver-like PointCloud2: x y z intensity (float32), ring (uint16), time (float32), with
    2 padding bytes after ring, and optionally rows of 2 x (width / 2) points with padded row_step."""
    types = typestore.types
    names = ["x", "y", "z", "intensity", "ring", "time"]
    offsets = [0, 4, 8, 12, 16, 20]
    codes = [7, 7, 7, 7, 4, 7]
    step = 24
    order = ">" if bigendian else "<"
    dtype = np.dtype(
        {
            "names": names,
            "formats": [order + c for c in ("f4", "f4", "f4", "f4", "u2", "f4")],
            "offsets": offsets,
            "itemsize": step,
        }
    )
    count = len(cloud["x"])
    records = np.zeros(count, dtype=dtype)
    for name in names:
        records[name] = cloud[name]
    height = 2 if pad_rows else 1
    width = count // height
    row = records.tobytes()
    row_step = width * step + pad_rows
    data = b"".join(row[r * width * step : (r + 1) * width * step] + bytes(pad_rows) for r in range(height))
    fields = [
        types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=c, count=1)
        for n, o, c in zip(names, offsets, codes, strict=True)
    ]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    ros1 = "seq" in types["std_msgs/msg/Header"].__dataclass_fields__
    header = types["std_msgs/msg/Header"](**({"seq": 7} if ros1 else {}), stamp=stamp, frame_id="velodyne")
    return types["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bigendian,
        point_step=step,
        row_step=row_step,
        data=np.frombuffer(data, dtype=np.uint8),
        is_dense=True,
    )


def pcd_bytes(body: bytes, **header: str) -> bytes:
    """A PCD file of x, y, z float32 fields whose header lines can be overridden (``POINTS="-5"``); a value of
    None leaves the line out. For writing malformed files on purpose."""
    lines = {"VERSION": "0.7", "FIELDS": "x y z", "SIZE": "4 4 4", "TYPE": "F F F", "COUNT": "1 1 1"}
    lines |= {"WIDTH": "3", "HEIGHT": "1", "VIEWPOINT": "0 0 0 1 0 0 0", "POINTS": "3", "DATA": "binary"}
    lines |= header
    return "".join(f"{key} {value}\n" for key, value in lines.items() if value is not None).encode() + body


def ply_bytes(header: list[str], body: bytes, fmt: str = "binary_little_endian") -> bytes:
    """A PLY file with the given element/property lines (written as they are, malformed or not)."""
    return ("\n".join(["ply", f"format {fmt} 1.0", *header, "end_header"]) + "\n").encode() + body


def npy_claiming(shape: tuple[int, ...], descr: str = "<f8", payload: bytes = bytes(48)) -> bytes:
    """The bytes of a ``.npy`` file whose header claims ``shape`` but which holds only ``payload``."""
    import io

    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": descr, "fortran_order": False, "shape": shape})
    return buffer.getvalue() + payload


def write_kitti_sequence(root: Path, scans: int = 3, times: str | bytes | None = None) -> Path:
    """``root/sequences/00`` with ``scans`` random float32 scans and, when given, that ``times.txt`` text."""
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(scans):
        np.random.default_rng(k).normal(size=(50, 4)).astype(np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
    if times is not None:
        (seq / "times.txt").write_bytes(times.encode() if isinstance(times, str) else times)
    return seq
