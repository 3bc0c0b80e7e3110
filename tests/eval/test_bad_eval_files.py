"""The files `loopclosure-eval` reads from users (ground truth, run folders, PointNetVLAD pickles): each malformed
one, written here, is a `FileFormatError` naming it."""

import json
import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from eval.groundtruth import RetrievalParams, load_ground_truth, retrieval_ground_truth, save_ground_truth
from eval.protocols.pnv import load_pnv_pickles
from eval.runfiles import read_loops_csv, read_run
from odometry.base.errors import FileFormatError
from odometry.base.pose_files import write_kitti_poses

BINARY = bytes(range(256)) * 2


def _retrieval_npz(root: Path) -> Path:
    rng = np.random.default_rng(0)
    gt = retrieval_ground_truth(rng.uniform(0, 50, (20, 2)), rng.uniform(0, 50, (8, 2)), RetrievalParams(10.0, 25.0))
    return save_ground_truth(root / "gt.npz", gt)


def _rewrite_npz(change: Callable[[dict], None]) -> Callable[[Path], Path]:
    def write(root: Path) -> Path:
        path = _retrieval_npz(root)
        with np.load(path) as data:
            arrays = {key: data[key] for key in data.files}
        change(arrays)
        np.savez(path, **arrays)
        return path

    return write


def _npz_member_claiming(root: Path) -> Path:
    path = _retrieval_npz(root)
    header = {"descr": "<i8", "fortran_order": False, "shape": (10**10,)}
    with zipfile.ZipFile(path, "a") as archive, archive.open("huge.npy", "w") as member:
        np.lib.format.write_array_header_1_0(member, header)
    return path


def _text(name: str, raw: bytes) -> Callable[[Path], Path]:
    def write(root: Path) -> Path:
        (root / name).write_bytes(raw)
        return root / name

    return write


def _json_with(change: Callable[[dict], object]) -> Callable[[Path], Path]:
    def write(root: Path) -> Path:
        rng = np.random.default_rng(1)
        gt = retrieval_ground_truth(
            rng.uniform(0, 50, (10, 2)), rng.uniform(0, 50, (4, 2)), RetrievalParams(10.0, 25.0)
        )
        path = save_ground_truth(root / "gt.json", gt)
        body = json.loads(path.read_text())
        path.write_text(json.dumps(change(body)))
        return path

    return write


def _set_array(name: str, value) -> Callable[[dict], dict]:
    def change(body: dict) -> dict:
        body["arrays"][name] = value
        return body

    return change


BAD_GROUND_TRUTH = {
    "npz holding an object array": (
        _rewrite_npz(lambda a: a.update(extra=np.array([{"x": 1}], dtype=object))),
        "array 'extra': holds Python objects",
    ),
    "npz member header claiming 10^10 values": (_npz_member_claiming, "array 'huge': header says shape"),
    "npz of strings": (_rewrite_npz(lambda a: a.update(positives=np.array(["a", "b"]))), "'positives' holds <U1"),
    "npz with offsets past the values": (
        _rewrite_npz(lambda a: a.update(positive_offsets=a["positive_offsets"] + 1000)),
        "do not index the",
    ),
    "npz without its header": (_rewrite_npz(lambda a: a.pop("header")), "not a ground-truth file"),
    "npz of random bytes": (_text("gt.npz", BINARY), "npz"),
    "json of random bytes": (_text("gt.json", BINARY), "binary, not text"),
    "json that is a list": (_json_with(lambda body: [body]), "schema None"),
    "json with text positives": (_json_with(_set_array("positives", ["a", "b"])), "holds <U1 values"),
    "json with ragged arrays": (_json_with(_set_array("positives", [[1], [2, 3]])), "not a ground-truth file"),
    "json with a positive outside the database": (
        _json_with(_set_array("positives", [10_000] * 99)),
        "outside the database|do not index",
    ),
}


@pytest.mark.parametrize(("write", "match"), BAD_GROUND_TRUTH.values(), ids=BAD_GROUND_TRUTH.keys())
def test_bad_ground_truth_files(tmp_path: Path, write, match: str):
    path = write(tmp_path)
    with pytest.raises(FileFormatError, match=match) as info:
        load_ground_truth(path)
    assert info.value.path == str(path) and str(info.value).count(str(path)) == 1  # named once: not re-wrapped


def _run_folder(root: Path, summary: bytes | None = None, loops: bytes | None = None) -> Path:
    write_kitti_poses(root / "poses_kitti.txt", np.repeat(np.eye(4)[None], 3, axis=0))
    if summary is not None:
        (root / "summary.json").write_bytes(summary)
    if loops is not None:
        (root / "loops.csv").write_bytes(loops)
    return root


@pytest.mark.parametrize(
    ("files", "name", "match"),
    [
        ({"summary": BINARY}, "summary.json", "binary, not text"),
        ({"summary": b"[1, 2]"}, "summary.json", "not a JSON object"),
        ({"summary": b"{broken"}, "summary.json", "not JSON"),
        ({"loops": BINARY}, "loops.csv", "binary, not text"),
        ({"loops": "query_id,caf\xe9\n".encode("latin-1")}, "loops.csv", "not UTF-8"),
    ],
    ids=["binary summary", "summary list", "broken summary", "binary loops", "latin-1 loops"],
)
def test_bad_run_folder_files(tmp_path: Path, files: dict, name: str, match: str):
    root = _run_folder(tmp_path, **files)
    with pytest.raises(FileFormatError, match=match) as info:
        read_run(root)
    assert info.value.path == str(root / name)
    if name == "loops.csv":
        with pytest.raises(FileFormatError, match=match):
            read_loops_csv(root / name)


def _pickle_pair(root: Path, database: list, queries: list) -> tuple[Path, Path]:
    db, q = root / "db.pickle", root / "q.pickle"
    db.write_bytes(pickle.dumps(database))
    q.write_bytes(pickle.dumps(queries))
    return db, q


ENTRY = {"query": "a.bin", "northing": 0.0, "easting": 0.0}
BAD_PICKLES = {
    "a position that is text": ([{0: ENTRY | {"northing": "north"}}], [{0: ENTRY}], "db", "are not numbers"),
    "a NaN position": ([{0: ENTRY | {"easting": float("nan")}}], [{0: ENTRY}], "db", "are not numbers"),
    "a positive that is text": ([{0: ENTRY}], [{0: ENTRY | {0: ["zero"]}}], "q", "are not indices"),
    "a positive that is a float": ([{0: ENTRY}], [{0: ENTRY | {0: [0.5]}}], "q", "are not indices"),
    "a negative positive": ([{0: ENTRY}], [{0: ENTRY | {0: [-1]}}], "q", "positives outside database run 0"),
    "a set of positives": ([{0: ENTRY}], [{0: ENTRY | {0: {0}}}], "q", "are not indices"),
}


@pytest.mark.parametrize(("database", "queries", "which", "match"), BAD_PICKLES.values(), ids=BAD_PICKLES.keys())
def test_bad_pnv_pickles(tmp_path: Path, database, queries, which: str, match: str):
    db, q = _pickle_pair(tmp_path, database, queries)
    with pytest.raises(FileFormatError, match=match) as info:
        load_pnv_pickles(db, q)
    assert info.value.path == str(db if which == "db" else q)
