"""Files from someone else: weights, PointNetVLAD pickles, configs and trajectories.

Opening one never runs code (crafted pickles that would create a marker file), and every malformed one is a
clear `loopclosure.errors` exception naming the file (tables of files each test writes itself).
"""

import math
import os
import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.protocols.pnv import load_pnv_pickles
from loopclosure.models.checkpoint import load_checkpoint, save_checkpoint
from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
from odometry.base.errors import ConfigError, FileFormatError, StampError, WeightsError
from odometry.base.pose_files import read_trajectory


class RunsShell:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class CallsExec:
    """Unpickling this runs Python code through ``builtins.exec`` that creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').close()",))


PAYLOADS = [RunsShell, CallsExec]


def _tiny_model() -> MinkUNeXt:
    return MinkUNeXt(MinkUNeXtConfig(width=0.125, out_channels=16, decoder_stages=1, keep_unused=False), seed=0)


# -------------------------------------------------------------------------------------- no code runs
@pytest.mark.parametrize("payload", PAYLOADS)
@pytest.mark.parametrize("where", ["top level", "inside the state_dict", "inside the header"])
def test_crafted_weights_run_no_code(tmp_path: Path, payload, where: str):
    from loopclosure.descriptor import load_descriptor

    marker, path = tmp_path / "marker", tmp_path / "weights.pt"
    save_checkpoint(path, _tiny_model())
    data = torch.load(path, weights_only=True)
    if where == "top level":
        data = payload(marker)
    elif where == "inside the state_dict":
        data["state_dict"]["conv0p1s1.kernel"] = payload(marker)
    else:
        data["header"]["training_data"] = payload(marker)
    torch.save(data, path)
    for load in (load_checkpoint, lambda p: load_descriptor("minkunext-si", weights=p)):
        with pytest.raises(WeightsError, match="pickled objects other than tensors") as info:
            load(path)
        assert info.value.path == str(path)
    assert not marker.exists()


@pytest.mark.parametrize("payload", PAYLOADS)
@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_crafted_pnv_pickle_runs_no_code(tmp_path: Path, payload, protocol: int):
    marker, path = tmp_path / "marker", tmp_path / "oxford_evaluation_database.pickle"
    path.write_bytes(pickle.dumps([{0: {"query": payload(marker), "northing": 0.0, "easting": 0.0}}], protocol))
    with pytest.raises(FileFormatError, match="not plain data: refused") as info:
        load_pnv_pickles(path, path)
    assert info.value.path == str(path) and not marker.exists()


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_pnv_pickles_as_the_benchmark_scripts_write_them_still_load(tmp_path: Path, protocol: int):
    """pandas' iterrows gave the generating scripts numpy.float64 positions; positives are lists or arrays."""
    database = [{i: {"query": f"run/{i}.bin", "northing": np.float64(i), "easting": np.float64(-i)} for i in range(3)}]
    queries = [
        {
            i: {"query": f"run/{i}.bin", "northing": np.float64(i), "easting": 0.5, 0: np.array([i], np.int64)}
            for i in range(2)
        }
        | {2: {"query": "run/2.bin", "northing": 2, "easting": np.float32(1), 0: [np.int64(1), 2]}}
    ]
    db, q = tmp_path / "db.pickle", tmp_path / "q.pickle"
    db.write_bytes(pickle.dumps(database, protocol))
    q.write_bytes(pickle.dumps(queries, protocol))
    sets = load_pnv_pickles(db, q)
    assert [e["northing"] for e in sets.database[0]] == [0.0, 1.0, 2.0]
    assert [p.tolist() for p in sets.positives(0, 0)] == [[0], [1], [1, 2]]


# -------------------------------------------------------------------------------------- weights
def _edit_weights(change: Callable[[dict], None]) -> Callable[[Path], Path]:
    def write(tmp_path: Path) -> Path:
        path = tmp_path / "weights.pt"
        save_checkpoint(path, _tiny_model(), loop_threshold=0.5)
        data = torch.load(path, weights_only=True)
        change(data)
        torch.save(data, path)
        return path

    return write


def _set(*keys_and_value):
    *keys, last, value = keys_and_value

    def change(data: dict) -> None:
        for key in keys:
            data = data[key]
        data[last] = value

    return change


def _fill_first(value: float) -> Callable[[dict], None]:
    def change(data: dict) -> None:
        data["state_dict"]["conv0p1s1.kernel"] = data["state_dict"]["conv0p1s1.kernel"].clone().fill_(value)

    return change


def _retype_first(dtype: torch.dtype) -> Callable[[dict], None]:
    def change(data: dict) -> None:
        data["state_dict"]["conv0p1s1.kernel"] = data["state_dict"]["conv0p1s1.kernel"].to(dtype)

    return change


BAD_WEIGHTS = {
    "loop_threshold abc": (_set("header", "loop_threshold", "abc"), "loop_threshold is 'abc': expected a positive"),
    "loop_threshold NaN": (_set("header", "loop_threshold", math.nan), "loop_threshold is nan"),
    "loop_threshold negative": (_set("header", "loop_threshold", -2.0), "loop_threshold is -2.0"),
    "loop_threshold true": (_set("header", "loop_threshold", True), "loop_threshold is True"),
    "NaN weights": (_fill_first(math.nan), "tensor 'conv0p1s1.kernel' holds 500 NaN or infinite values"),
    "infinite weights": (_fill_first(math.inf), "tensor 'conv0p1s1.kernel' holds 500 NaN"),
    "complex weights": (_retype_first(torch.complex64), "'conv0p1s1.kernel' holds torch.complex64 values"),
    "integer weights": (_retype_first(torch.int64), "conv0p1s1.kernel: file torch.int64 vs model torch.float32"),
    "a header width of 2000 (170 TB of weights)": (
        _set("header", "model_config", "width", 2000.0),
        r"shape mismatches \['conv0p1s1.kernel: file \(125, 1, 4\) vs model \(125, 1, 64000\)",
    ),
    "a header width that is text": (_set("header", "model_config", "width", "wide"), "invalid model config"),
    "sensors that are text": (_set("header", "sensors", "vlp16"), "sensors is 'vlp16': expected a list"),
    "a sensor that is a number": (_set("header", "sensors", [16]), "expected sensor names"),
    "an unknown header field": (_set("header", "trained_by", "me"), r"unknown field\(s\) \['trained_by'\]"),
    "a format_version that is text": (_set("format_version", "1"), "format_version '1' is not an integer"),
    "a header that is a list": (_set("header", [1, 2]), "no header dict"),
    "no state_dict": (lambda data: data.pop("state_dict"), "no state_dict of tensors"),
}


@pytest.mark.parametrize(("change", "match"), BAD_WEIGHTS.values(), ids=BAD_WEIGHTS.keys())
def test_bad_weights_are_refused_when_read(tmp_path: Path, change, match: str):
    path = _edit_weights(change)(tmp_path)
    with pytest.raises(WeightsError, match=match) as info:
        load_checkpoint(path)
    assert info.value.path == str(path)


def test_weights_of_random_bytes_and_of_a_non_dict(tmp_path: Path):
    path = tmp_path / "w.pt"
    path.write_bytes(os.urandom(2000))
    with pytest.raises(WeightsError, match="cannot read the checkpoint") as info:
        load_checkpoint(path)
    assert info.value.path == str(path)
    torch.save([torch.zeros(3)], path)
    with pytest.raises(WeightsError, match="expected a dict of tensors, found list"):
        load_checkpoint(path)


# -------------------------------------------------------------------------------------- configs
def _slam_config(path: Path):
    from loopclosure.slam import SlamConfig

    return SlamConfig.from_yaml(path)


def _train_config(path: Path):
    from loopclosure.training.config import TrainConfig

    return TrainConfig.from_yaml(path)


BAD_CONFIGS = {
    "random bytes": (bytes(range(256)) * 3, "binary, not text", "both"),
    "latin-1 text": ("loop_closer: caf\xe9\n".encode("latin-1"), "not UTF-8 text", "both"),
    "YAML that nests 10,000 deep": (b"[" * 10_000 + b"]" * 10_000, "nests too deeply|not valid YAML", "both"),
    "a list at the top": (b"- 1\n- 2\n", "must be a mapping of option: value, found a list", "both"),
    "broken YAML": (b"epochs: [1, 2\n", "not valid YAML", "both"),
    "a key given twice": (b"read_workers: 1\nseed: 1\nread_workers: 2\n", "key 'read_workers' is given twice", "slam"),
    "a nested key given twice": (b"data:\n  take_every: 2\n  take_every: 5\n", "'take_every' is given twice", "train"),
    "an unhashable key": (b"? [1, 2]\n: 3\n", "unhashable|not valid YAML", "both"),
    # The radius must be above 0, which NaN is not: the range check names it before the finite-number check.
    "a .nan radius": (b"data:\n  positive_radius_m: .nan\n", r"positive_radius_m\s+Input should be greater", "train"),
    "a 'nan' text radius": (b"data:\n  positive_radius_m: nan\n", r"positive_radius_m\s+.*input_value='nan'", "train"),
    "an infinite jitter": (b"augment:\n  jitter_sigma: .inf\n", "augment.jitter_sigma is inf", "train"),
    "a .nan threshold": (b"loop_closer:\n  detector:\n    max_descriptor_distance: .nan\n", "input_value=nan", "slam"),
    "a threshold of -1": (b"loop_closer:\n  detector:\n    max_descriptor_distance: -1\n", "greater than 0", "slam"),
    "a threshold of abc": (b"loop_closer:\n  detector:\n    max_descriptor_distance: abc\n", "valid number", "slam"),
}


CONFIG_READERS = {"slam": _slam_config, "train": _train_config}
CONFIG_CASES = [
    pytest.param(CONFIG_READERS[kind], raw, match, id=f"{kind}: {name}")
    for name, (raw, match, which) in BAD_CONFIGS.items()
    for kind in CONFIG_READERS
    if which in ("both", kind)
]


@pytest.mark.parametrize(("read", "raw", "match"), CONFIG_CASES)
def test_bad_config_files_are_a_config_error_naming_them(tmp_path: Path, read, raw: bytes, match: str):
    path = tmp_path / "config.yaml"
    path.write_bytes(raw)
    with pytest.raises(ConfigError, match=match) as info:
        read(path)
    assert info.value.path == str(path)


def test_a_config_path_that_is_a_folder(tmp_path: Path):
    with pytest.raises(ConfigError, match="is a folder") as info:
        _slam_config(tmp_path)
    assert info.value.path == str(tmp_path)


def test_an_empty_config_is_the_defaults(tmp_path: Path):
    from loopclosure.slam import SlamConfig

    (tmp_path / "empty.yaml").write_text("# nothing set\n")
    assert _slam_config(tmp_path / "empty.yaml") == SlamConfig()


# -------------------------------------------------------------------------------------- trajectories
IDENTITY = "1 0 0 0 0 1 0 0 0 0 1 0\n"
BAD_TRAJECTORIES = {
    "random bytes": (bytes(range(256)) * 2, "auto", FileFormatError, "binary, not text"),
    "random bytes read as TUM": (bytes(range(1, 256)) * 2, "tum", FileFormatError, r"not UTF-8 text \(byte 0x80"),
    "a NUL byte on line 3": ((IDENTITY * 2 + "\0\n").encode(), "kitti", FileFormatError, "NUL byte on line 3"),
    "latin-1 comment": (("# caf\xe9\n" + IDENTITY).encode("latin-1"), "auto", FileFormatError, "line 1"),
    "TUM zero quaternion": (b"0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n", "tum", FileFormatError, "pose 2 .* norm 0"),
    "TUM stamps going back": (b"1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", "tum", StampError, "line 2: stamp 0.0"),
    "TUM equal stamps": (b"1 0 0 0 0 0 0 1\n# x\n1 0 0 0 0 0 0 1\n", "tum", StampError, "line 3: stamp 1.0 equals"),
    "KITTI scaled rotation": ((IDENTITY + "2 0 0 0 0 2 0 0 0 0 2 0\n").encode(), "kitti", FileFormatError, "pose 2"),
    "KITTI reflection": (b"-1 0 0 0 0 1 0 0 0 0 1 0\n", "kitti", FileFormatError, "pose 1 .* rotation"),
    "a NaN value": ((IDENTITY + "1 0 0 nan 0 1 0 0 0 0 1 0\n").encode(), "kitti", FileFormatError, "line 2 .* NaN"),
    "a word": ((IDENTITY + "1 0 0 x 0 1 0 0 0 0 1 0\n").encode(), "kitti", FileFormatError, "line 2 is not numeric"),
}


@pytest.mark.parametrize(("raw", "fmt", "error", "match"), BAD_TRAJECTORIES.values(), ids=BAD_TRAJECTORIES.keys())
def test_bad_trajectory_files_name_the_file_and_line(tmp_path: Path, raw: bytes, fmt: str, error, match: str):
    path = tmp_path / "trajectory.txt"
    path.write_bytes(raw)
    with pytest.raises(error, match=match) as info:
        read_trajectory(path, fmt)
    assert info.value.path == str(path)
