import json
import struct

import numpy as np
import pytest
from _loop_world import closed_drive, drive

from loopclosure.closer import LoopCloser
from loopclosure.mapstore import MAGIC, load_map, save_map
from loopclosure.merge import merge_maps
from odometry.base.errors import DataError, MapFileError
from odometry.base.geometry import invert, rotation_angle


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    closer = closed_drive()[0]
    path = tmp_path_factory.mktemp("map") / "town.lcmap"
    closer.save(path)
    return closer, path


def test_save_then_load_gives_the_same_map(saved):
    closer, path = saved
    loaded = LoopCloser.load(path)
    assert sorted(loaded.keyframes) == sorted(closer.keyframes)
    for id, kf in closer.keyframes.items():
        other = loaded.keyframes[id]
        np.testing.assert_array_equal(other.pose, kf.pose)
        np.testing.assert_array_equal(other.descriptor, kf.descriptor)
        np.testing.assert_array_equal(other.cloud, kf.cloud)
        assert (other.stamp, other.travelled, other.frame_index) == (kf.stamp, kf.travelled, kf.frame_index)
    before, after = closer.optimized_poses(), loaded.optimized_poses()
    for id in before:
        np.testing.assert_array_equal(after[id], before[id])
    assert len(loaded.constraints) == len(closer.constraints)
    for a, b in zip(closer.constraints, loaded.constraints, strict=True):
        assert (a.query_id, a.match_id, a.accepted, a.reason) == (b.query_id, b.match_id, b.accepted, b.reason)
        np.testing.assert_array_equal(a.relative_pose, b.relative_pose)
        np.testing.assert_array_equal(a.information, b.information)
    assert loaded.config == closer.config
    assert len(loaded.graph.loops) == sum(c.accepted for c in closer.constraints)


def test_loaded_map_relocalises_and_keeps_closing_loops(saved):
    closer, path = saved
    loaded = LoopCloser.load(path)
    gt, odo, scans = drive()
    result = loaded.localize(scans[36])
    assert result is not None
    expected = closer.optimized_poses()[result.match_id] @ invert(gt[result.match_id]) @ gt[36]
    assert np.linalg.norm(result.pose[:3, 3] - expected[:3, 3]) < 0.2


@pytest.mark.parametrize("damage", ["flip", "truncate", "header", "magic"])
def test_damaged_map_file_raises_map_file_error_naming_it(saved, tmp_path, damage):
    _, path = saved
    data = bytearray(path.read_bytes())
    bad = tmp_path / f"{damage}.lcmap"
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
    elif damage == "truncate":
        data = data[: len(data) - 100]
    elif damage == "header":
        data[len(MAGIC) + 6] = ord("}")
    else:
        data[:4] = b"PK\x03\x04"
    bad.write_bytes(bytes(data))
    with pytest.raises(MapFileError, match=damage) as err:
        LoopCloser.load(bad)
    assert err.value.path == str(bad)


def test_wrong_format_version_and_missing_file(tmp_path):
    path = tmp_path / "v.lcmap"
    save_map(path, {"ids": np.arange(3)})
    data = path.read_bytes()
    (length,) = struct.unpack("<I", data[len(MAGIC) : len(MAGIC) + 4])
    header = json.loads(data[len(MAGIC) + 4 : len(MAGIC) + 4 + length])
    header["format_version"] = 99
    text = json.dumps(header).encode()
    path.write_bytes(MAGIC + struct.pack("<I", len(text)) + text + data[len(MAGIC) + 4 + length :])
    with pytest.raises(MapFileError, match="version 99"):
        load_map(path)
    with pytest.raises(MapFileError, match="does not exist"):
        load_map(tmp_path / "none.lcmap")


def test_round_trip_of_plain_arrays_is_exact(tmp_path):
    arrays = {"a": np.random.default_rng(0).normal(size=(5, 4, 4)), "s": np.array("text")}
    save_map(tmp_path / "m.lcmap", arrays)
    header, back = load_map(tmp_path / "m.lcmap")
    assert header["format_version"] == 1 and len(header["sha256"]) == 64
    np.testing.assert_array_equal(back["a"], arrays["a"])
    assert str(back["s"]) == "text"


def test_merge_a_second_session_into_the_map(saved):
    gt, odo, scans = drive()
    merged = LoopCloser.load(saved[1])
    # a second session over the same square, started elsewhere: its odometry frame is its own first pose
    session = LoopCloser("scancontext")
    start = gt[10]
    for k, i in enumerate(range(10, 26)):
        session.add_keyframe(k, scans[i], None, invert(start) @ gt[i], stamp=100.0 + k)
    before = len(merged.keyframes)
    links = merge_maps(merged, session)
    assert links and all(c.accepted for c in links[:1])
    offset = max(range(before)) + 1
    assert len(merged.keyframes) == before + 16
    assert {merged.keyframes[offset + k].session for k in range(16)} == {1}
    poses = merged.optimized_poses()
    map_from_gt = poses[0] @ invert(gt[0])  # the first session's map frame vs ground truth
    for k, i in enumerate(range(10, 26)):
        expected = map_from_gt @ gt[i]
        E = invert(expected) @ poses[offset + k]
        assert np.linalg.norm(E[:3, 3]) < 0.5 and np.degrees(rotation_angle(E)) < 2.0
    with pytest.raises(DataError, match="collide"):
        merge_maps(merged, session, id_offset=0)


@pytest.fixture(scope="module")
def campus(tmp_path_factory):
    """A map of session 0 of a small two-session sim:campus (ground-truth poses), saved to disk."""
    sim = pytest.importorskip("odometry.sim")
    sessions = sim.open_sessions("sim:campus?sessions=2&sensor=vlp16&length_m=300&deskewed=1")
    first = sessions[0]
    closer = LoopCloser("scancontext", sensor=first.sensor)
    for i in range(0, len(first), 8):
        frame = first[i]
        closer.add_keyframe(i, frame.points, frame.intensity, first.gt_poses[i], stamp=frame.stamp)
    path = tmp_path_factory.mktemp("campus") / "campus0.lcmap"
    closer.save(path)
    return path, closer, sessions[1]


def test_relocalise_a_second_campus_session_against_the_saved_map(campus):
    path, closer, second = campus
    loaded = LoopCloser.load(path, sensor=second.sensor)
    keyframe_xyz = np.array([kf.pose[:3, 3] for kf in closer.keyframes.values()])
    gap = np.linalg.norm(second.gt_poses[:, None, :3, 3] - keyframe_xyz[None], axis=2).min(axis=1)
    near = np.where(gap < 1.5)[0]
    assert len(near) >= 6
    found = 0
    for i in near[np.linspace(0, len(near) - 1, 6).astype(int)]:
        frame = second[int(i)]
        result = loaded.localize(frame.points, frame.intensity)
        if result is None:  # another season and other parked cars: some scans overlap too little to verify
            continue
        found += 1
        E = invert(second.gt_poses[i]) @ result.pose
        assert np.linalg.norm(E[:3, 3]) < 0.5 and np.degrees(rotation_angle(E)) < 2.0, i
    assert found >= 4
    # a scan of another world is not relocalised anywhere
    _, _, elsewhere = drive()
    assert loaded.localize(elsewhere[5]) is None
