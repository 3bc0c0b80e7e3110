"""One-file keyframe maps: save what relocalisation and merging need, load it back or fail clearly.

File: the magic bytes ``LCMAP\\0\\0\\1``, a little-endian uint32 header length, a UTF-8 JSON header
(``format_version``, ``library_version``, ``payload_bytes``, ``sha256`` of the payload) and the payload, an
``.npz`` archive of plain arrays (no pickles), written atomically (`save_map` / `load_map`).

Arrays (`write_map` / `read_map` turn a `MapContent` into them and back): keyframe ids, frame indices, stamps,
travelled distances, sessions, odometry and optimised poses, descriptors (with a flag for undescribed
keyframes), the downsampled clouds (concatenated, with offsets), every verified loop constraint (accepted or
not, with its reason), each keyframe's measured up and its covariance (NaN where none; files written before
gravity factors read back without them), and JSON strings for the
loop-closer config and the descriptor's name and options.
A file that is truncated, altered, not a map, or of another format version raises ``MapFileError`` naming it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from loopclosure import __version__
from loopclosure.types import Keyframe, LoopConstraint
from odometry.base.errors import MapFileError
from odometry.base.files import atomic_write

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


@dataclass
class MapContent:
    """What a map file holds.

    Attributes:
        keyframes: in id order; their ``points`` and ``intensity`` are not stored (None when read back).
        optimized_poses: keyframe id -> (4, 4) optimised ``T_world_sensor``.
        constraints: every verified loop constraint, accepted or not.
        config: the loop closer's config as JSON.
        descriptor: ``{"name": ..., "options": {...}}``, enough to rebuild the descriptor by name.
        descriptor_dim: length of the descriptor vectors.
    """

    keyframes: list[Keyframe]
    optimized_poses: dict[int, np.ndarray]
    constraints: list[LoopConstraint]
    config: str
    descriptor: dict
    descriptor_dim: int


def write_map(path: str | os.PathLike[str], content: MapContent) -> None:
    """`MapContent` as the arrays of the module docstring, in one checksummed map file."""
    kfs, cons = content.keyframes, content.constraints
    descriptors = np.zeros((len(kfs), content.descriptor_dim), dtype=np.float32)
    for row, k in enumerate(kfs):
        if k.descriptor is not None:
            descriptors[row] = k.descriptor
    clouds = [k.cloud.astype(np.float32) for k in kfs]
    arrays = {
        "ids": np.array([k.id for k in kfs], dtype=np.int64),
        "frame_index": np.array([k.frame_index for k in kfs], dtype=np.int64),
        "stamps": np.array([k.stamp for k in kfs], dtype=np.float64),
        "travelled": np.array([k.travelled for k in kfs], dtype=np.float64),
        "sessions": np.array([k.session for k in kfs], dtype=np.int64),
        "odometry_poses": np.array([k.pose for k in kfs], dtype=np.float64).reshape(-1, 4, 4),
        "optimized_poses": np.array([content.optimized_poses[k.id] for k in kfs], dtype=np.float64).reshape(-1, 4, 4),
        "described": np.array([k.descriptor is not None for k in kfs], dtype=bool),
        "descriptors": descriptors,
        "cloud_points": np.concatenate(clouds) if clouds else np.zeros((0, 3), dtype=np.float32),
        "cloud_offsets": np.cumsum([0] + [len(c) for c in clouds]).astype(np.int64),
        "loop_ids": np.array([[c.query_id, c.match_id, c.num_inliers] for c in cons], dtype=np.int64).reshape(-1, 3),
        "loop_poses": np.array([c.relative_pose for c in cons], dtype=np.float64).reshape(-1, 4, 4),
        "loop_information": np.array([c.information for c in cons], dtype=np.float64).reshape(-1, 6, 6),
        "loop_scores": np.array(
            [[c.descriptor_distance, c.rmse, c.inlier_ratio, c.yaw_init] for c in cons], dtype=np.float64
        ).reshape(-1, 4),
        "loop_accepted": np.array([c.accepted for c in cons], dtype=bool),
        "loop_reasons": np.array(json.dumps([c.reason for c in cons])),
        "config": np.array(content.config),
        "descriptor": np.array(json.dumps(content.descriptor)),
        "up": np.array([np.full(3, np.nan) if k.up is None else k.up for k in kfs], dtype=np.float64).reshape(-1, 3),
        "up_covariance": np.array(
            [np.full((3, 3), np.nan) if k.up is None else k.up_covariance for k in kfs], dtype=np.float64
        ).reshape(-1, 3, 3),
    }
    save_map(path, arrays)


#: The arrays of a map file: dtype kind ("i" integer, "f" float, "b" bool, "U" text) and shape, whose letters
#: are the counts every array must agree on: n keyframes, m loop constraints, p cloud points, d descriptor values.
ARRAYS = {
    "ids": ("i", ("n",)),
    "frame_index": ("i", ("n",)),
    "stamps": ("f", ("n",)),
    "travelled": ("f", ("n",)),
    "sessions": ("i", ("n",)),
    "odometry_poses": ("f", ("n", 4, 4)),
    "optimized_poses": ("f", ("n", 4, 4)),
    "described": ("b", ("n",)),
    "descriptors": ("f", ("n", "d")),
    "cloud_points": ("f", ("p", 3)),
    "cloud_offsets": ("i", ("n+1",)),
    "loop_ids": ("i", ("m", 3)),
    "loop_poses": ("f", ("m", 4, 4)),
    "loop_information": ("f", ("m", 6, 6)),
    "loop_scores": ("f", ("m", 4)),
    "loop_accepted": ("b", ("m",)),
    "loop_reasons": ("U", ()),
    "config": ("U", ()),
    "descriptor": ("U", ()),
}
#: Arrays a file may lack (written before they existed), checked like `ARRAYS` where present.
OPTIONAL_ARRAYS = {
    "up": ("f", ("n", 3)),
    "up_covariance": ("f", ("n", 3, 3)),
}
_KINDS = {"i": "iu", "f": "f", "b": "b", "U": "U"}
_KIND_NAMES = {"i": "integers", "f": "floats", "b": "booleans", "U": "text"}


def check_arrays(a: dict[str, np.ndarray], path: str | os.PathLike[str]) -> None:
    """Every array of `ARRAYS` is there with its dtype and a shape that agrees with the others, and the values
    hang together (unique ids, cloud offsets that cut the cloud, loops between known keyframes, rigid finite
    poses): a checksum catches a damaged file, this a crafted or mis-written one. ``MapFileError`` names the
    file and the array."""
    sizes: dict[str, int] = {}
    optional = {name: spec for name, spec in OPTIONAL_ARRAYS.items() if name in a}
    for name, (kind, shape) in {**ARRAYS, **optional}.items():
        if name not in a:
            raise MapFileError(f"map array {name!r} is missing", path=path)
        array = a[name]
        if array.dtype.kind not in _KINDS[kind]:
            raise MapFileError(f"map array {name!r} holds {array.dtype}, expected {_KIND_NAMES[kind]}", path=path)
        if array.ndim != len(shape):
            raise MapFileError(f"map array {name!r} has shape {array.shape}, expected {len(shape)} axes", path=path)
        for axis, (size, want) in enumerate(zip(array.shape, shape, strict=True)):
            if isinstance(want, str):
                count = size - 1 if want == "n+1" else size
                want = sizes.setdefault(want.removesuffix("+1"), count) + (1 if want == "n+1" else 0)
            if size != want:
                raise MapFileError(
                    f"map array {name!r} has {size} entries on axis {axis}, the other arrays say {want}", path=path
                )
    _check_values(a, path)


def _check_values(a: dict[str, np.ndarray], path) -> None:
    def bad(name: str, problem: str) -> MapFileError:
        return MapFileError(f"map array {name!r}: {problem}", path=path)

    ids = a["ids"]
    if len(np.unique(ids)) != len(ids) or (ids < 0).any():
        raise bad("ids", "keyframe ids must be distinct and non-negative")
    offsets = a["cloud_offsets"]
    if offsets[0] != 0 or (np.diff(offsets) < 0).any() or offsets[-1] != len(a["cloud_points"]):
        raise bad("cloud_offsets", f"offsets must rise from 0 to the {len(a['cloud_points'])} cloud points")
    for name in ("cloud_points", "odometry_poses", "optimized_poses"):
        if not np.isfinite(a[name]).all():
            raise bad(name, "holds NaN or infinite values")
    if "up" in a:  # NaN rows: no up measured; others unit vectors with a finite covariance
        measured = ~np.isnan(a["up"]).any(axis=1)
        if (
            not np.isfinite(a["up"][measured]).all()
            or (np.abs(np.linalg.norm(a["up"][measured], axis=1) - 1) > 1e-6).any()
        ):
            raise bad("up", "a measured up must be a finite unit vector")
        if "up_covariance" in a and not np.isfinite(a["up_covariance"][measured]).all():
            raise bad("up_covariance", "holds NaN or infinite values where up was measured")
    if not np.isfinite(a["descriptors"][a["described"]]).all():
        raise bad("descriptors", "a described keyframe's descriptor holds NaN or infinite values")
    accepted = a["loop_accepted"]
    for name in ("odometry_poses", "optimized_poses", "loop_poses"):
        poses = a[name][accepted] if name == "loop_poses" else a[name]
        rotations = poses[:, :3, :3]
        rigid = np.abs(np.einsum("kji,kjl->kil", rotations, rotations) - np.eye(3)).max(initial=0.0) < 1e-5
        if not (rigid and np.isfinite(poses).all() and (poses[:, 3] == [0, 0, 0, 1]).all()):
            raise bad(name, "holds a matrix that is not a rigid transform")
    if not np.isfinite(a["loop_information"][accepted]).all():
        raise bad("loop_information", "an accepted loop's information matrix holds NaN or infinite values")
    loops = a["loop_ids"]
    if len(loops) and (~np.isin(loops[:, :2], ids)).any():
        raise bad("loop_ids", "a loop refers to a keyframe id that is not in the map")
    if (loops[:, 2] < 0).any():
        raise bad("loop_ids", "a loop has a negative inlier count")
    reasons = _json(a, "loop_reasons", path)
    if not (isinstance(reasons, list) and len(reasons) == len(loops) and all(isinstance(r, str) for r in reasons)):
        raise bad("loop_reasons", f"expected a JSON list of {len(loops)} strings")
    descriptor = _json(a, "descriptor", path)
    if not (
        isinstance(descriptor, dict)
        and isinstance(descriptor.get("name"), str)
        and isinstance(descriptor.get("options"), dict)
    ):
        raise bad("descriptor", 'expected a JSON object {"name": text, "options": {...}}')


def _json(a: dict[str, np.ndarray], name: str, path):
    try:
        return json.loads(str(a[name]))
    except json.JSONDecodeError as err:
        raise MapFileError(f"map array {name!r} is not valid JSON: {err}", path=path) from None


def read_map(path: str | os.PathLike[str]) -> MapContent:
    """The `MapContent` of a file written by `write_map`; ``MapFileError`` when an array is missing or bad
    (`check_arrays`)."""
    _, a = load_map(path)
    check_arrays(a, path)
    try:
        reasons = json.loads(str(a["loop_reasons"]))
        descriptor = json.loads(str(a["descriptor"]))
        offsets = a["cloud_offsets"]
        keyframes = [
            Keyframe(
                id=id,
                frame_index=int(a["frame_index"][row]),
                stamp=float(a["stamps"][row]),
                pose=a["odometry_poses"][row].copy(),
                points=None,
                intensity=None,
                cloud=a["cloud_points"][offsets[row] : offsets[row + 1]].copy(),
                descriptor=a["descriptors"][row].copy() if a["described"][row] else None,
                travelled=float(a["travelled"][row]),
                session=int(a["sessions"][row]),
                up=_measured(a["up"][row]) if "up" in a else None,
                up_covariance=_measured(a["up_covariance"][row]) if "up_covariance" in a else None,
            )
            for row, id in enumerate(a["ids"].tolist())
        ]
        optimized = {k.id: a["optimized_poses"][row] for row, k in enumerate(keyframes)}
        constraints = []
        for row, reason in enumerate(reasons):
            query_id, match_id, num_inliers = (int(v) for v in a["loop_ids"][row])
            scores = a["loop_scores"][row]
            constraints.append(
                LoopConstraint(
                    query_id=query_id,
                    match_id=match_id,
                    relative_pose=a["loop_poses"][row].copy(),
                    information=a["loop_information"][row].copy(),
                    descriptor_distance=float(scores[0]),
                    rmse=float(scores[1]),
                    inlier_ratio=float(scores[2]),
                    yaw_init=float(scores[3]),
                    accepted=bool(a["loop_accepted"][row]),
                    reason=reason,
                    num_inliers=num_inliers,
                )
            )
        return MapContent(keyframes, optimized, constraints, str(a["config"]), descriptor, a["descriptors"].shape[1])
    except (KeyError, IndexError, TypeError, ValueError) as err:  # what check_arrays could not foresee
        raise MapFileError(f"map content is not valid: {err}", path=path) from None


def _measured(values: np.ndarray) -> np.ndarray | None:
    """A stored measurement, or None where it was written as NaN (none measured)."""
    return None if np.isnan(values).any() else values.copy()
