"""A run checks what it needs before the first frame, keeps what it finished however it stops, flushes its
records during the run, and handles a reader failure on one frame the same way for every reader."""

from __future__ import annotations

import errno
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _street import StreetSequence

from loopclosure.slam import SlamConfig, run_localize, run_slam
from loopclosure.slam import run_folder as run_folder_module
from loopclosure.slam.frames import fill_unknown_stamps
from loopclosure.slam.outputs import RUN_FILES
from odometry.base import files as files_module
from odometry.base.errors import ConfigError, DataError, EmptyScanError, OutputFolderError, StampError
from odometry.base.pose_files import read_kitti_poses, read_tum_poses


def _config(**changes) -> SlamConfig:
    """In this process, no read-ahead, no plot, flushed only at the end (unless changed)."""
    base = {"read_workers": 0, "odometry_process": False, "output": {"plot": False, "flush_every_s": None}}
    for key, value in changes.items():
        if key == "output":
            base["output"] |= value
        else:
            base[key] = value
    return SlamConfig.model_validate(base)


def _run(sequence, out, config=None, **kw):
    return run_slam(sequence, config or _config(), out, descriptor="scancontext", progress=False, **kw)


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


# ------------------------------------------------------------------------------------ before the first frame
def _earlier_run(out: Path) -> None:
    out.mkdir()
    (out / "poses_kitti.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")


@pytest.mark.parametrize(
    ("prepare", "match"),
    [
        (lambda out: out.write_text("not a folder"), "is a file, not a folder"),
        (_earlier_run, "holds the outputs of an earlier run \\(poses_kitti.txt\\).*--overwrite"),
    ],
    ids=["out-is-a-file", "earlier-run"],
)
def test_the_outputs_folder_is_checked_before_the_first_frame(tmp_path, prepare, match):
    out = tmp_path / "out"
    prepare(out)
    sequence = StreetSequence(10)
    with pytest.raises(OutputFolderError, match=match) as info:
        _run(sequence, out)
    assert info.value.path == str(out) and sequence.reads == []


def test_too_little_room_is_found_before_the_first_frame(tmp_path, monkeypatch):
    free = 3_000_000
    monkeypatch.setattr(files_module.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**9, 0, free))
    sequence = StreetSequence(40)
    with pytest.raises(OutputFolderError, match="need about 4.7 MB and the disk has 3.0 MB free"):
        _run(sequence, tmp_path / "out")
    assert sequence.reads == []
    assert run_folder_module.expected_output_bytes(40) == 2_000_000 + 40 * 67_000  # the documented estimate


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real 1 MiB tmpfs (root, where mount works), else skip."""
    point = tmp_path / "mnt"
    point.mkdir()
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a tmpfs needs root")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(point)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield point
    finally:
        subprocess.run(["umount", "-l", str(point)], check=False)


def test_a_full_and_a_read_only_disk_for_real(small_tmpfs):
    sequence = StreetSequence(40)
    with pytest.raises(OutputFolderError, match="need about .* MB free"):
        _run(sequence, small_tmpfs / "full")
    subprocess.run(["mount", "-o", "remount,ro", str(small_tmpfs)], check=True)
    with pytest.raises(OutputFolderError, match="Read-only file system"):
        _run(sequence, small_tmpfs / "ro")
    assert sequence.reads == []


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes in read-only folders")
def test_a_folder_without_write_permission(tmp_path):
    out = tmp_path / "locked"
    out.mkdir()
    out.chmod(0o555)
    try:
        with pytest.raises(OutputFolderError, match="cannot write the outputs folder: Permission denied"):
            _run(StreetSequence(10), out)
    finally:
        out.chmod(0o755)


def test_overwrite_replaces_the_earlier_run_and_nothing_else(tmp_path):
    out = tmp_path / "out"
    _run(StreetSequence(20), out)
    (out / "notes.txt").write_text("mine")
    (out / ".summary.json.abc123.tmp").write_text("left by a kill")
    result = _run(StreetSequence(8), out, overwrite=True)
    assert len(read_kitti_poses(out / "poses_kitti.txt")) == len(result.poses) == 8
    assert _summary(out)["frames"] == 8
    assert (out / "notes.txt").read_text() == "mine"
    assert not list(out.glob(".*.tmp"))
    assert {p.name for p in out.iterdir()} <= set(RUN_FILES) | {"notes.txt"}


def test_a_leftover_temporary_file_alone_is_cleared_without_overwrite(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".poses_kitti.txt.x1.tmp").write_text("half")
    _run(StreetSequence(6), out)
    assert not list(out.glob(".*.tmp")) and _summary(out)["finished"] is True


def test_max_frames_and_stamps_are_checked_before_the_first_frame(tmp_path):
    for bad in (0, -3, 2.5, True):
        sequence = StreetSequence(10)
        with pytest.raises(ConfigError, match="max_frames must be a whole number of frames >= 1"):
            _run(sequence, tmp_path / "a", max_frames=bad)
        assert sequence.reads == []
    stamps = np.arange(10) / 10.0
    stamps[6] = stamps[5]
    sequence = StreetSequence(10, stamps=stamps)
    with pytest.raises(StampError, match="frame 6: stamp 0.5 equals the one before it"):
        _run(sequence, tmp_path / "b")
    assert sequence.reads == [] and not (tmp_path / "b").exists()
    # Beyond max_frames the stamps are not this run's business.
    assert len(_run(StreetSequence(10, stamps=stamps), tmp_path / "c", max_frames=5).poses) == 5


# ------------------------------------------------------------------------------------------- during a run
def test_a_write_that_fails_mid_run_is_a_clear_error(tmp_path, monkeypatch):
    real, calls = files_module.tempfile.mkstemp, []

    def mkstemp(*args, **kw):
        calls.append(kw.get("prefix"))
        if len(calls) > 12:  # the first flush goes through; the disk fills during the second
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*args, **kw)

    monkeypatch.setattr(files_module.tempfile, "mkstemp", mkstemp)
    out = tmp_path / "out"
    with pytest.raises(OutputFolderError, match="cannot write the file: No space left on device"):
        with pytest.warns(UserWarning, match="writing the partial outputs failed"):
            _run(StreetSequence(30), out, _config(output={"flush_every_s": 1e-9}))
    assert _summary(out)["frames"] >= 1  # the flush before the disk filled is whole


def test_flushes_hold_every_finished_frame_and_do_not_change_the_run(tmp_path):
    out = tmp_path / "flushed"
    seen = {}

    class Watched(StreetSequence):
        def _load(self, index):
            if index:
                seen[index] = _summary(out)["frames"]
            return super()._load(index)

    flushed = _run(Watched(30), out, _config(output={"flush_every_s": 1e-9}))
    # Flushed after every frame: reading frame k, the run folder already holds frames 0..k-1.
    assert seen == {k: k for k in range(1, 30)}
    plain = _run(StreetSequence(30), tmp_path / "plain")
    np.testing.assert_array_equal(flushed.poses, plain.poses)
    assert flushed.keyframe_frames == plain.keyframe_frames
    summary = _summary(out)
    assert summary["finished"] is True and summary["stopped_by"] is None
    assert summary["timings"]["outputs"]["calls"] == 30  # the flushes (the final write is timed after it)


@pytest.mark.parametrize(
    "failure",
    [struct.error("unpack requires a buffer of 16 bytes"), IndexError("list index out of range"), OSError(5, "EIO")],
    ids=["struct.error", "IndexError", "OSError"],
)
def test_any_reader_failure_skips_that_frame_with_a_counted_warning(tmp_path, failure):
    sequence = StreetSequence(20, failures={7: failure})
    with pytest.warns(
        UserWarning, match=f"frame 7 skipped: street:test: frame 7: the reader failed: {type(failure).__name__}"
    ):
        result = _run(sequence, tmp_path)
    assert len(result.poses) == 20 and result.summary["frames_skipped"] == 1
    assert type(failure).__name__ in result.summary["skipped"][0]["reason"]


@pytest.mark.parametrize(
    ("odometry_process", "read_workers"),
    [(False, 0), (False, 1), (True, 0), (True, 1)],
    ids=["inline", "pool", "child", "child+pool"],
)
def test_a_reader_failure_is_handled_the_same_way_however_frames_are_read(tmp_path, odometry_process, read_workers):
    modes = {"odometry_process": odometry_process, "read_workers": read_workers}
    skipping = StreetSequence(16, failures={5: ZeroDivisionError("a reader bug")})
    with pytest.warns(UserWarning, match="frame 5 skipped: .*the reader failed: ZeroDivisionError: a reader bug"):
        result = _run(skipping, tmp_path / "skip", _config(**modes))
    assert result.summary["frames_skipped"] == 1 and len(result.poses) == 16
    stopping = StreetSequence(16, failures={5: ZeroDivisionError("a reader bug")})
    with pytest.raises(DataError, match="frame 5: the reader failed: ZeroDivisionError: a reader bug"):
        _run(stopping, tmp_path / "stop", _config(frame_errors="stop", **modes))
    summary = _summary(tmp_path / "stop")
    assert summary["frames"] == 5 and summary["finished"] is False and summary["stopped_by"] == "error"
    assert len(read_kitti_poses(tmp_path / "stop" / "poses_kitti.txt")) == 5


def test_a_run_that_registered_no_frame_is_an_error_after_writing_what_it_has(tmp_path):
    empty = {k: EmptyScanError("scan holds no point", path="s.npy", frame=k) for k in range(12)}
    with (
        pytest.warns(UserWarning, match="skipped"),
        pytest.raises(DataError, match="no frame could be registered: all 12"),
    ):
        _run(StreetSequence(12, failures=empty), tmp_path)
    assert _summary(tmp_path)["frames_skipped"] == 12


def test_unknown_stamps_of_failed_frames_are_interpolated():
    nan = float("nan")
    filled = fill_unknown_stamps([nan, 1.0, nan, nan, 1.3, nan], rate_hz=10.0)
    np.testing.assert_allclose(filled, [0.9, 1.0, 1.1, 1.2, 1.3, 1.4])
    np.testing.assert_allclose(fill_unknown_stamps([nan, nan], rate_hz=5.0), [0.0, 0.2])


# ------------------------------------------------------------------------------------------------ localize
@pytest.fixture(scope="module")
def street_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("map")
    _run(StreetSequence(40), out)
    return out / "map.lcmap"


def test_ctrl_c_on_localize_writes_what_it_finished(street_map, tmp_path):
    sequence = StreetSequence(30, failures={18: KeyboardInterrupt()})
    with pytest.raises(KeyboardInterrupt):
        run_localize(street_map, sequence, _config(), tmp_path, progress=False)
    summary = _summary(tmp_path)
    assert summary["frames"] == 18 and summary["finished"] is False and summary["stopped_by"] == "SIGINT"
    assert summary["keyframes_localised"] >= 1
    stamps, poses = read_tum_poses(tmp_path / "poses_tum.txt")
    assert 0 < len(poses) <= 18
    rows = (tmp_path / "localize.csv").read_text().splitlines()
    assert len(rows) == summary["keyframes_tried"] + 1


def test_localize_checks_its_folder_and_refuses_an_earlier_run(street_map, tmp_path):
    run_localize(street_map, StreetSequence(10), _config(), tmp_path, progress=False)
    assert _summary(tmp_path)["finished"] is True
    with pytest.raises(OutputFolderError, match="earlier run"):
        run_localize(street_map, StreetSequence(10), _config(), tmp_path, progress=False)
    empty = {k: EmptyScanError("scan holds no point", frame=k) for k in range(6)}
    with pytest.warns(UserWarning), pytest.raises(DataError, match="no frame could be registered"):
        run_localize(street_map, StreetSequence(6, failures=empty), _config(), tmp_path, overwrite=True, progress=False)
