from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402
from scan_writers import velodyne_cloud, velodyne_pointcloud2  # noqa: E402

from odometry.base.errors import ConfigError  # noqa: E402
from odometry.datasets import open_sequence  # noqa: E402

PCL2 = "sensor_msgs/msg/PointCloud2"
T0 = 1_700_000_000


def _check(sequence, clouds, stamps_ns) -> None:
    assert len(sequence) == len(clouds)
    # float64 seconds near 1.7e9 resolve 0.24 us
    np.testing.assert_allclose(sequence.stamps, np.asarray(stamps_ns) * 1e-9, rtol=0, atol=5e-7)
    frames = list(sequence)
    for frame, cloud in zip(frames, clouds, strict=True):
        np.testing.assert_array_equal(frame.points, np.column_stack([cloud["x"], cloud["y"], cloud["z"]]))
        np.testing.assert_array_equal(frame.intensity, cloud["intensity"])
        np.testing.assert_array_equal(frame.ring, cloud["ring"])
        np.testing.assert_array_equal(frame.times, cloud["time"].astype(np.float64))
    # Random access (backwards included) gives the same frames as streaming.
    for index in (2, 0, 1):
        np.testing.assert_array_equal(sequence[index].points, frames[index].points)


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_ros2_bag(tmp_path: Path, storage):
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    clouds = [velodyne_cloud(k) for k in range(3)]
    stamps = [T0 * 10**9 + k * 100_000_000 + 17 for k in range(3)]
    bag = tmp_path / "bag2"
    with Writer2(bag, version=9, storage_plugin=storage) as writer:
        points = writer.add_connection("/velodyne_points", PCL2, typestore=typestore)
        other = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=typestore)
        for k, (cloud, stamp) in enumerate(zip(clouds, stamps, strict=True)):
            msg = velodyne_pointcloud2(typestore, cloud, stamp, bigendian=k == 1, pad_rows=8 if k == 2 else 0)
            writer.write(points, stamp + 5, typestore.serialize_cdr(msg, PCL2))
            text = typestore.types["std_msgs/msg/String"](data="hello")
            writer.write(other, stamp + 6, typestore.serialize_cdr(text, "std_msgs/msg/String"))
    _check(open_sequence(f"rosbag:{bag}"), clouds, stamps)
    _check(open_sequence(f"{bag}?topic=/velodyne_points"), clouds, stamps)  # bare path: detected as a bag
    if storage == StoragePlugin.MCAP:
        # The same MCAP file on its own, without the metadata.yaml of its bag folder.
        bare = tmp_path / "alone.mcap"
        bare.write_bytes(next(bag.glob("*.mcap")).read_bytes())
        _check(open_sequence(f"{bare}"), clouds, stamps)


def test_ros1_bag_and_topic_choice(tmp_path: Path):
    typestore = get_typestore(Stores.ROS1_NOETIC)
    clouds = [velodyne_cloud(10 + k) for k in range(3)]
    stamps = [T0 * 10**9 + k * 100_000_000 for k in range(3)]
    bag = tmp_path / "run.bag"
    with Writer1(bag) as writer:
        front = writer.add_connection("/front/points", PCL2, typestore=typestore)
        rear = writer.add_connection("/rear/points", PCL2, typestore=typestore)
        for cloud, stamp in zip(clouds, stamps, strict=True):
            writer.write(front, stamp, typestore.serialize_ros1(velodyne_pointcloud2(typestore, cloud, stamp), PCL2))
            rear_msg = velodyne_pointcloud2(typestore, velodyne_cloud(99, 10), stamp)
            writer.write(rear, stamp, typestore.serialize_ros1(rear_msg, PCL2))
    with pytest.raises(ConfigError, match="/front/points, /rear/points"):
        open_sequence(f"rosbag:{bag}")
    _check(open_sequence(f"rosbag:{bag}?topic=/front/points"), clouds, stamps)
    assert len(open_sequence(f"rosbag:{bag}?topic=/rear/points")[2]) == 10


def test_missing_rosbags_is_a_clear_error(tmp_path: Path, monkeypatch):
    import sys

    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # what an install without the extra sees
    with pytest.raises(ConfigError, match=r"loopclosure\[rosbag\]"):
        open_sequence(f"rosbag:{bag}")


def test_unknown_pointfield_datatype(tmp_path: Path):
    from odometry.base.errors import FileFormatError

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    msg = velodyne_pointcloud2(typestore, velodyne_cloud(0), T0 * 10**9)
    msg.fields[3].datatype = 42
    bag = tmp_path / "bag"
    with Writer2(bag, version=9) as writer:
        connection = writer.add_connection("/points", PCL2, typestore=typestore)
        writer.write(connection, T0 * 10**9, typestore.serialize_cdr(msg, PCL2))
    with pytest.raises(FileFormatError, match="PointField 'intensity' has unknown datatype 42") as info:
        open_sequence(f"rosbag:{bag}")[0]
    assert info.value.path == str(bag)


def _bag_with_stamps(tmp_path: Path, header_ns: list[int]) -> Path:
    """A ROS 2 bag whose messages have these header stamps and bag record times 1 ms apart."""
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "bag"
    with Writer2(bag, version=9) as writer:
        connection = writer.add_connection("/points", PCL2, typestore=typestore)
        for k, stamp in enumerate(header_ns):
            msg = velodyne_pointcloud2(typestore, velodyne_cloud(k), stamp)
            writer.write(connection, T0 * 10**9 + k * 10**6, typestore.serialize_cdr(msg, PCL2))
    return bag


@pytest.mark.parametrize("header_ns", [[0, 0, 0], [3 * 10**9, 2 * 10**9, 10**9]], ids=["zero", "backwards"])
def test_header_stamps_that_do_not_increase_are_an_error_at_open(tmp_path: Path, header_ns: list[int]):
    from odometry.base.errors import StampError

    bag = _bag_with_stamps(tmp_path, header_ns)
    with pytest.raises(StampError, match="message 1 of /points: header stamp .* stamp=bag") as info:
        open_sequence(f"rosbag:{bag}")
    assert info.value.path == str(bag) and info.value.frame == 1
    # stamp=bag: the times the bag recorded, 1 ms apart.
    recorded = open_sequence(f"rosbag:{bag}?stamp=bag")
    np.testing.assert_allclose(recorded.stamps - T0, [0.0, 1e-3, 2e-3], atol=1e-6)
    assert [frame.stamp for frame in recorded] == list(recorded.stamps)
    with pytest.raises(ConfigError, match="stamp='receive': expected header or bag"):
        open_sequence(f"rosbag:{bag}?stamp=receive")


def test_a_later_stamp_that_goes_back_fails_that_frame_only(tmp_path: Path):
    from odometry.base.errors import StampError

    bag = _bag_with_stamps(tmp_path, [10**9, 2 * 10**9, 15 * 10**8, 3 * 10**9])
    sequence = open_sequence(f"rosbag:{bag}")
    with pytest.raises(StampError, match="message 2 of /points") as info:
        sequence.stamps  # noqa: B018
    assert info.value.frame == 2
    assert sequence[1].stamp == 2.0
    with pytest.raises(StampError, match="message 2 of /points: header stamp 1.5 is not later .* \\(2.0\\)"):
        sequence[2]
    assert sequence[3].stamp == 3.0  # compared with the last good stamp; the stream goes on
    with pytest.raises(StampError, match="message 2"):
        list(sequence)


def test_unknown_and_repeated_options_on_a_bag(tmp_path: Path):
    bag = _bag_with_stamps(tmp_path, [10**9, 2 * 10**9])
    with pytest.raises(ConfigError, match=r"topik \(did you mean topic\?\)"):
        open_sequence(f"rosbag:{bag}?topik=/points")
    with pytest.raises(ConfigError, match="topic given more than once"):
        open_sequence(f"rosbag:{bag}?topic=/points&topic=/points")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda msg: setattr(msg.fields[5], "offset", 22), "PointField 'time' ends at byte 26, past point_step 24"),
        (lambda msg: setattr(msg.fields[1], "name", "x"), "PointField 'x' appears twice"),
    ],
    ids=["field past point_step", "field named twice"],
)
def test_pointcloud2_layout_that_does_not_fit(change, match):
    from odometry.base.errors import FileFormatError
    from odometry.datasets.rosbag import pointcloud2_fields

    msg = velodyne_pointcloud2(get_typestore(Stores.ROS2_HUMBLE), velodyne_cloud(0), T0 * 10**9)
    change(msg)
    with pytest.raises(FileFormatError, match=match) as info:
        pointcloud2_fields(msg, Path("run.bag"), 3)
    assert info.value.path == "run.bag" and "message 3" in str(info.value)


def test_slam_on_a_bag_whose_header_stamps_are_all_zero_stops_before_the_first_frame(tmp_path: Path):
    from typer.testing import CliRunner

    from loopclosure.cli import app

    bag = _bag_with_stamps(tmp_path, [0, 0, 0])
    result = CliRunner().invoke(app, ["slam", f"rosbag:{bag}", "--out", str(tmp_path / "out")], env={"COLUMNS": "500"})
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "message 1 of /points: header stamp 0.0 is not later than the one before it" in result.output
    assert "stamp=bag" in result.output and not (tmp_path / "out").exists()
