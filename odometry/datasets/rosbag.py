"""ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) through `rosbags` (the optional ``[rosbag]`` extra).

URI: ``rosbag:PATH?topic=/points`` where PATH is a ROS 1 ``.bag`` file or a ROS 2 bag folder (the one with
``metadata.yaml``; a ``.db3``/``.mcap`` file inside such a folder is taken as the folder), or a bare
``.mcap`` file (read with rosbags' MCAP storage reader and the schemas the file carries). Without
``topic=`` the only ``sensor_msgs/PointCloud2`` topic is used; several is an error that lists them.

Each PointCloud2 message is one frame: ``x``, ``y``, ``z`` and the optional intensity, per-point time and
ring fields named as in `odometry.datasets.common` (``intensity``, ``t``, ``time``, ``ring``...), decoded
with the message's own offsets, ``point_step``, ``row_step`` and endianness. Options: ``sensor=generic``,
``nonfinite=drop|raise``, ``time_unit=auto|s|ms|us|ns``, and ``stamp=header|bag``: the frame stamp is the
message's header stamp (the default) or the time the bag recorded the message (for drivers that leave the
header stamp at zero or let it jump back).

Frames are read by streaming through the bag: in-order access is one pass; going back restarts the pass.
`stamps` costs one pass the first time it is asked for. Stamps must strictly increase in bag order: a
message whose stamp is not later than the last good one before it is a `StampError` naming the bag, the topic
and the message, raised when that message is read (the frames after it read on), or by `stamps`, which reads
them all. The first two messages are read when the bag is opened, so that a driver that leaves every header
stamp at zero is an error at once, not a frame into a run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from odometry.base.errors import ConfigError, DataError, FileFormatError, StampError
from odometry.base.sensors import SensorProfile
from odometry.datasets import SequenceURI
from odometry.datasets.common import frame_from_fields, nonfinite_option, sensor_option, time_unit_option
from odometry.frame import Frame, NonFinitePolicy, Sequence

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: sensor_msgs/PointField datatype constants -> numpy type codes.
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
STAMP_SOURCES = ("header", "bag")

OPTIONS = frozenset({"topic", "sensor", "nonfinite", "time_unit", "stamp"})


def _anyreader():
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise ConfigError(
            "reading ROS bags needs the optional 'rosbags' package: pip install 'loopclosure[rosbag]'"
        ) from None
    return AnyReader


class McapFileReader:
    """A bare MCAP file (no ``metadata.yaml``) through rosbags' MCAP storage reader, offering the calls of
    ``AnyReader`` that `RosbagSequence` makes."""

    def __init__(self, paths: list[Path]):
        from rosbags.rosbag2.storage_mcap import McapReader

        self._storage = McapReader(paths[0])
        self.connections: list = []
        self.typestore = None

    def open(self) -> None:
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self._storage.open()
        self.connections = list(self._storage.connections)
        # Standard messages come from the ROS 2 store; definitions the file carries add custom types.
        typestore = get_typestore(Stores.ROS2_HUMBLE)
        carried = {}
        for connection in self.connections:
            if connection.msgdef.format == MessageDefinitionFormat.MSG:
                carried.update(get_types_from_msg(connection.msgdef.data, connection.msgtype))
        typestore.register({name: value for name, value in carried.items() if name not in typestore.fielddefs})
        self.typestore = typestore

    def messages(self, connections: list) -> Iterator[tuple[Any, int, bytes]]:
        yield from self._storage.messages(connections)

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self.typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        self._storage.close()


def is_bare_mcap(path: Path) -> bool:
    return path.is_file() and path.suffix == ".mcap" and not (path.parent / "metadata.yaml").is_file()


def bag_path(path: Path) -> Path:
    """The path rosbags opens: a ROS 1 ``.bag`` file, a ROS 2 bag folder or a bare ``.mcap`` file."""
    if not path.exists():
        raise DataError("bag does not exist", path=path)
    if is_bare_mcap(path):
        return path
    if path.is_file() and path.suffix in {".db3", ".mcap"}:
        if not (path.parent / "metadata.yaml").is_file():
            raise DataError("no metadata.yaml beside this ROS 2 storage file", path=path)
        return path.parent
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise DataError("folder is not a ROS 2 bag (no metadata.yaml)", path=path)
    return path


def pointcloud2_fields(msg: Any, source: Path, index: int) -> dict[str, np.ndarray]:
    """Named per-point arrays of a ``sensor_msgs/PointCloud2`` message."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for field in msg.fields:
        code = POINTFIELD_TYPES.get(field.datatype)
        if code is None:
            raise FileFormatError(f"PointField {field.name!r} has unknown datatype {field.datatype}", path=source)
        end = field.offset + np.dtype(code).itemsize * max(field.count, 1)
        if end > msg.point_step:
            raise FileFormatError(
                f"message {index}: PointField {field.name!r} ends at byte {end}, past point_step {msg.point_step}",
                path=source,
            )
        if field.name in names:
            raise FileFormatError(f"message {index}: PointField {field.name!r} appears twice", path=source)
        names.append(field.name)
        formats.append((order + code, (field.count,)) if field.count > 1 else order + code)
        offsets.append(field.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    data = np.asarray(msg.data, dtype=np.uint8)
    count = msg.height * msg.width
    if len(data) < msg.height * msg.row_step or msg.row_step < msg.width * msg.point_step:
        raise FileFormatError(
            f"message {index}: {len(data)} data bytes for {msg.height} rows of {msg.row_step} "
            f"({msg.width} points of {msg.point_step} bytes)",
            path=source,
        )
    rows = data[: msg.height * msg.row_step].reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step]
    points = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype, count=count)
    out = {}
    for name in names:
        column = points[name]
        column = column[:, 0] if column.ndim > 1 else column
        out[name] = column.astype(column.dtype.newbyteorder("="))
    return out


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


class RosbagSequence(Sequence):
    stamps_known = False

    def __init__(
        self,
        path: Path,
        topic: str | None,
        sensor: SensorProfile,
        nonfinite: NonFinitePolicy = "drop",
        time_unit: str = "auto",
        stamp: str = "header",
    ):
        if stamp not in STAMP_SOURCES:
            raise ConfigError(f"stamp={stamp!r}: expected header or bag", path=path)
        self.stamp_source = stamp
        self.path = bag_path(path)
        self.sensor = sensor
        self.nonfinite = nonfinite
        self.time_unit = time_unit
        any_reader = _anyreader()  # also tells a user without the extra what to install
        self._reader_class = McapFileReader if is_bare_mcap(self.path) else any_reader
        self._reader = None
        self._cursor: Iterator | None = None
        self._position = 0
        self._stamps: np.ndarray | None = None
        reader = self._open()
        clouds = sorted({c.topic for c in reader.connections if c.msgtype == POINTCLOUD2})
        if topic is None:
            if len(clouds) != 1:
                found = ", ".join(clouds) or "none"
                raise ConfigError(f"pick the PointCloud2 topic with ?topic= (found: {found})", path=self.path)
            topic = clouds[0]
        elif topic not in clouds:
            raise DataError(f"no PointCloud2 topic {topic!r} in the bag (found: {', '.join(clouds)})", path=self.path)
        self.topic = topic
        self.name = f"{self.path.stem}{topic.replace('/', '_')}"
        self._connections = [c for c in reader.connections if c.topic == topic]
        self._count = sum(c.msgcount for c in self._connections)
        for _ in zip(range(2), self._messages(strict=True), strict=False):
            pass

    def _open(self):
        if self._reader is None:
            try:
                self._reader = self._reader_class([self.path])
                self._reader.open()
            except Exception as err:  # rosbags raises its own error types for unreadable bags
                self._reader = None
                raise FileFormatError(f"cannot open bag: {err}", path=self.path) from None
        return self._reader

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader, self._cursor = None, None

    def __len__(self) -> int:
        return self._count

    def _messages(self, strict: bool) -> Iterator[tuple[float, Any] | DataError]:
        """(stamp, message) in bag order; a message that cannot be decoded, or whose stamp is not later than the
        last good one, is its `DataError`: raised (``strict``) or yielded in its place."""
        reader = self._open()
        previous = None
        for index, (connection, recorded_ns, raw) in enumerate(reader.messages(connections=self._connections)):
            try:
                msg, stamp = self._decode(connection, recorded_ns, raw, index, previous)
            except DataError as err:
                if strict:
                    raise
                yield err
                continue
            previous = stamp
            yield stamp, msg

    def _decode(self, connection, recorded_ns: int, raw: bytes, index: int, previous: float | None):
        try:
            msg = self._open().deserialize(raw, connection.msgtype)
        except Exception as err:
            raise FileFormatError(
                f"message {index}: cannot decode a {connection.msgtype} message: {err}", path=self.path, frame=index
            ) from None
        stamp = recorded_ns * 1e-9 if self.stamp_source == "bag" else _stamp(msg)
        if previous is not None and not stamp > previous:
            hint = "" if self.stamp_source == "bag" else "; stamp=bag takes the times the bag recorded instead"
            raise StampError(
                f"message {index} of {self.topic}: {self.stamp_source} stamp {stamp!r} is not later than the one "
                f"before it ({previous!r}){hint}",
                path=self.path,
                frame=index,
            )
        return msg, stamp

    def _message(self, index: int) -> tuple[float, Any]:
        if self._cursor is None or index < self._position:
            self._cursor, self._position = self._messages(strict=False), 0
        while self._position < index:
            next(self._cursor)
            self._position += 1
        self._position += 1
        item = next(self._cursor)
        if isinstance(item, DataError):
            raise item
        return item

    @property
    def stamps(self) -> np.ndarray:
        if self._stamps is None:
            self._stamps = np.asarray([stamp for stamp, _ in self._messages(strict=True)], dtype=np.float64)
        return self._stamps

    def _frame(self, stamped: tuple[float, Any], index: int) -> Frame:
        stamp, msg = stamped
        return frame_from_fields(
            pointcloud2_fields(msg, self.path, index),
            source=f"{self.path}{self.topic}",
            index=index,
            stamp=stamp,
            nonfinite=self.nonfinite,
            time_unit=self.time_unit,
        )

    def _load(self, index: int) -> Frame:
        return self._frame(self._message(index), index)

    def __iter__(self) -> Iterator[Frame]:
        for index, stamped in enumerate(self._messages(strict=True)):
            yield self._frame(stamped, index)


def open_rosbag(uri: SequenceURI) -> RosbagSequence:
    return RosbagSequence(
        Path(uri.path).expanduser(),
        uri.option("topic"),
        sensor_option(uri, "generic"),
        nonfinite_option(uri),
        time_unit_option(uri),
        uri.option("stamp", "header"),
    )
