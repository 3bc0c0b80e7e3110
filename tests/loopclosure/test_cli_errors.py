"""Both CLIs given bad values, as a new user would: every case ends with one clear error line and exit status 2,
never a traceback, and never a run that exits 0 having produced nothing."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from _street import StreetSequence, write_street
from typer.testing import CliRunner

from eval.cli import app as eval_app
from loopclosure.cli import app
from loopclosure.mapstore import load_map, save_map
from loopclosure.slam import SlamConfig, run_slam


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A folder of scans, one of all-NaN scans, a run with its map, a file, a folder, random bytes."""
    root = tmp_path_factory.mktemp("cli")
    scans = write_street(root / "street", 12)
    nans = root / "nans"
    nans.mkdir()
    for k in range(6):
        np.save(nans / f"{k:06d}.npy", np.full((50, 3), np.nan, np.float32))
    config = SlamConfig.model_validate({"read_workers": 0, "odometry_process": False, "output": {"plot": False}})
    run_slam(StreetSequence(40), config, root / "run", descriptor="scancontext", progress=False)
    (root / "a_file").write_text("text")
    (root / "a_folder").mkdir()
    (root / "random.bin").write_bytes(np.random.default_rng(0).bytes(2000))
    (root / "slam.yaml").write_text(config.to_yaml())
    return {
        "scans": f"folder:{scans}",
        "nans": f"folder:{nans}",
        "run": root / "run",
        "map": root / "run" / "map.lcmap",
        "file": root / "a_file",
        "folder": root / "a_folder",
        "random": root / "random.bin",
        "config": root / "slam.yaml",
        "root": root,
    }


def _invoke(cli, args: list[str]):
    result = CliRunner().invoke(cli, [str(a) for a in args], env={"COLUMNS": "1000"})  # no wrapped lines
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    return result.exit_code, " ".join(result.output.split())


# (case id, CLI, arguments with {placeholders} from `files`, the error's words)
CASES = [
    ("info-negative-max-frames", app, ["info", "--max-frames", "-3", "{scans}"], "Invalid value for '--max-frames'"),
    ("info-zero-max-frames", app, ["info", "--max-frames", "0", "{scans}"], "Invalid value for '--max-frames'"),
    ("info-missing-folder", app, ["info", "folder:{root}/none"], "scan folder does not exist"),
    ("info-unknown-scheme", app, ["info", "bogus:/x"], "bogus"),
    (
        "slam-negative-max-frames",
        app,
        ["slam", "{scans}", "--max-frames", "-3", "--out", "{root}/o1"],
        "Invalid value for '--max-frames'",
    ),
    ("slam-out-is-a-file", app, ["slam", "{scans}", "--out", "{file}"], "is a file, not a folder"),
    ("slam-earlier-run", app, ["slam", "{scans}", "--out", "{run}"], "holds the outputs of an earlier run"),
    ("slam-config-random-bytes", app, ["slam", "{scans}", "--config", "{random}"], "binary, not text"),
    ("slam-config-folder", app, ["slam", "{scans}", "--config", "{folder}"], "is a folder, not a YAML file"),
    ("slam-unknown-descriptor", app, ["slam", "{scans}", "--descriptor", "pointnet"], "unknown descriptor"),
    ("slam-missing-weights", app, ["slam", "{scans}", "--weights", "{root}/none.pt"], "does not exist"),
    ("dump-config-into-a-folder", app, ["dump-config", "{folder}"], "a folder of that name is in the way"),
    ("map-info-missing", app, ["map", "info", "{root}/none.lcmap"], "map file does not exist"),
    ("map-info-random", app, ["map", "info", "{random}"], "not a loopclosure map file"),
    ("map-merge-out-folder", app, ["map", "merge", "{map}", "{map}", "--out", "{folder}"], "is a folder"),
    (
        "localize-zero-max-frames",
        app,
        ["localize", "{map}", "{scans}", "--max-frames", "0"],
        "Invalid value for '--max-frames'",
    ),
    ("localize-out-is-a-file", app, ["localize", "{map}", "{scans}", "--out", "{file}"], "is a file, not a folder"),
    ("train-zero-epochs", app, ["train", "{config}", "--epochs", "0"], "Invalid value for '--epochs'"),
    ("export-weights-missing", app, ["export-weights", "{root}/none.pt", "{root}/w.pt"], "file does not exist"),
    ("export-weights-random", app, ["export-weights", "{random}", "{root}/w.pt"], "cannot read the training"),
    ("eval-trajectory-json-folder", eval_app, ["trajectory", "--gt", "{run}/poses_kitti.txt", "--est",
     "{run}/poses_kitti.txt", "--json", "{folder}"], "a folder of that name is in the way"),
    ("eval-trajectory-negative-max-diff", eval_app, ["trajectory", "--gt", "{run}/poses_kitti.txt", "--est",
     "{run}/poses_kitti.txt", "--max-diff", "-1"], "Invalid value for '--max-diff'"),
    ("eval-loops-zero-revisit", eval_app, ["loops", "{run}", "--gt-poses", "{run}/poses_kitti.txt", "--revisit",
     "0"], "must be above 0"),
    ("eval-loops-zero-window", eval_app, ["loops", "{run}", "--gt-poses", "{run}/poses_kitti.txt", "--window-m", "0"],
     "must be above 0"),
    ("eval-recall-every-zero", eval_app, ["recall", "{scans}", "--every", "0"], "Invalid value for '--every'"),
    ("eval-report-out-file", eval_app, ["report", "{run}", "--out", "{file}"], "File exists"),
    ("eval-sim-preview-frame", eval_app, ["sim", "preview", "sim:town?frames=3", "{root}/p", "--frame", "9"],
     "frame 9 is not a frame"),
    ("eval-sim-unknown-scenario", eval_app, ["sim", "export", "sim:bogus", "{root}/e"], "unknown simulator scenario"),
]  # fmt: skip


@pytest.mark.parametrize(("cli", "args", "words"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_values_are_one_clear_error_with_exit_status_2(files, cli, args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a run without --out would make results/ here
    code, output = _invoke(cli, [a.format(**files) for a in args])
    assert code == 2 and re.search(re.escape(words), output), output


def test_a_run_in_which_every_frame_was_skipped_exits_2_with_its_outputs(files, tmp_path):
    code, output = _invoke(app, ["slam", files["nans"], "--out", tmp_path / "nans"])
    assert code == 2 and "no frame could be registered: all 6 were skipped" in output
    assert f"{tmp_path / 'nans'}/" in output  # says where the outputs of the skipped frames are
    assert json.loads((tmp_path / "nans" / "summary.json").read_text())["frames_skipped"] == 6
    code, output = _invoke(app, ["localize", files["map"], files["nans"], "--out", tmp_path / "loc"])
    assert code == 2 and "no frame could be registered" in output


# A map file whose checksum is right and whose arrays are not: crafted or written by a broken tool.
CRAFTED = {
    "missing-key": (lambda a: a.pop("stamps"), "'stamps' is missing"),
    "short-array": (lambda a: a.update(frame_index=a["frame_index"][:-1]), "'frame_index' has"),
    "float-ids": (lambda a: a.update(ids=a["ids"].astype(float)), "'ids' holds float64, expected integers"),
    "text-sessions": (lambda a: a.update(sessions=np.array(["s"] * len(a["ids"]))), "'sessions' holds <U1"),
    "loop-to-nowhere": (
        lambda a: a.update(
            loop_ids=np.array([[0, 999, 5]]), loop_poses=np.eye(4)[None], loop_accepted=np.ones(1, bool),
            loop_information=np.eye(6)[None], loop_scores=np.zeros((1, 4)), loop_reasons=np.array('["ok"]'),
        ),
        "a loop refers to a keyframe id that is not in the map",
    ),
    "offsets-backwards": (lambda a: a.update(cloud_offsets=a["cloud_offsets"][::-1].copy()), "'cloud_offsets'"),
    "nan-pose": (lambda a: a["optimized_poses"].__setitem__((0, 0, 3), np.nan), "'optimized_poses': holds NaN"),
    "sheared-pose": (lambda a: a["odometry_poses"].__setitem__((1, 0, 1), 0.5), "not a rigid transform"),
    "duplicate-ids": (lambda a: a.update(ids=np.zeros_like(a["ids"])), "ids must be distinct"),
    "descriptor-3d": (lambda a: a.update(descriptors=a["descriptors"][..., None]), "expected 2 axes"),
    "descriptor-json": (lambda a: a.update(descriptor=np.array("{bad")), "'descriptor' is not valid JSON"),
    "descriptor-a-path": (lambda a: a.update(descriptor=np.array('{"name": "/tmp/x.pt", "options": {}}')),
                          "is not one of"),
    "descriptor-options": (lambda a: a.update(descriptor=np.array('{"name": "minkunext-si", "options": {"x": 1}}')),
                           "does not take its options"),
    "reasons-count": (lambda a: a.update(loop_reasons=np.array('["a", "b"]')), "JSON list of 0 strings"),
    "up-not-unit": (lambda a: a["up"].__setitem__(0, [0.0, 0.0, 2.0]), "'up': a measured up must be a finite unit"),
    "up-short": (lambda a: a.update(up=a["up"][:-1]), "'up' has"),
}  # fmt: skip


@pytest.mark.parametrize("craft", list(CRAFTED), ids=list(CRAFTED))
def test_crafted_map_files_are_refused_naming_the_file_and_the_array(files, tmp_path, craft):
    change, words = CRAFTED[craft]
    _, arrays = load_map(files["map"])
    arrays = {name: value.copy() for name, value in arrays.items()}
    change(arrays)
    crafted = tmp_path / f"{craft}.lcmap"
    save_map(crafted, arrays)  # a right checksum
    for args in (
        ["map", "info", crafted],
        ["map", "merge", files["map"], crafted, "--out", tmp_path / "merged.lcmap"],
        ["localize", crafted, files["scans"], "--out", tmp_path / "loc"],
    ):
        code, output = _invoke(app, args)
        assert code == 2 and str(crafted) in output and words in output, (args, output)
    assert not (tmp_path / "merged.lcmap").exists() and not (tmp_path / "loc").exists()
