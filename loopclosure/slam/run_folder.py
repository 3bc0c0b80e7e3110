"""The outputs folder of a run, checked before the first frame, so that a run never does its work and then
finds it cannot write it.

`prepare_run_folder` makes sure the folder can take the run: it is a folder (created when missing), a file can
be written in it, and its disk has room for the expected outputs (`expected_output_bytes`). A run never leaves
a folder that mixes two runs' files: a folder that holds an earlier run's outputs is refused, unless
``overwrite``, which deletes those files first (the files of the run's table only: other files in the folder are
left alone). The temporary files that a run killed while writing may leave (``.NAME.*.tmp``) are deleted in
either case. Without a folder, a run gets a new ``results/<date>_<time>`` (`new_run_folder`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from loopclosure.slam.outputs import new_run_folder
from odometry.base.errors import OutputFolderError
from odometry.base.files import check_room, writing

#: Bytes per frame of a SLAM run's outputs, with some margin over what was measured (300 KITTI HDL-64E frames,
#: 72 keyframes: map.lcmap 34 KB per frame, map.ply 10 KB, the four pose files and the graph 1 KB; the
#: 1374-frame VLP-16 demo: 21, 8 and 1 KB).
BYTES_PER_FRAME = {"records": 2_000, "map.lcmap": 50_000, "map.ply": 15_000}
#: The plot, the config, the summary and the loops of a run.
FIXED_BYTES = 2_000_000


def expected_output_bytes(frames: int, save_map: bool = True) -> int:
    """The room a run over ``frames`` frames is checked to have (see `BYTES_PER_FRAME`)."""
    per_frame = BYTES_PER_FRAME["records"] + BYTES_PER_FRAME["map.ply"]
    if save_map:
        per_frame += BYTES_PER_FRAME["map.lcmap"]
    return FIXED_BYTES + frames * per_frame


def outputs_folder(
    out_dir: str | os.PathLike[str] | None,
    run_files: Iterable[str],
    needed_bytes: int,
    overwrite: bool = False,
    root: str | os.PathLike[str] = "results",
) -> Path:
    """The checked outputs folder of a run: ``out_dir`` (`prepare_run_folder`), or without one a new folder
    under ``root`` (`new_run_folder`), made once ``root`` is known to take the run."""
    if out_dir is not None:
        return prepare_run_folder(out_dir, run_files, needed_bytes, overwrite)
    return new_run_folder(prepare_run_folder(root, (), needed_bytes))


def prepare_run_folder(
    folder: str | os.PathLike[str], run_files: Iterable[str], needed_bytes: int, overwrite: bool = False
) -> Path:
    """Check (and create) the outputs ``folder`` of a run that writes ``run_files``; `OutputFolderError` when it
    cannot take them (see the module docstring)."""
    folder = Path(folder)
    run_files = tuple(run_files)
    if folder.exists() and not folder.is_dir():
        raise OutputFolderError("is a file, not a folder: name a folder for the outputs", path=folder)
    with writing(folder, "outputs folder"):
        folder.mkdir(parents=True, exist_ok=True)
    earlier = sorted(name for name in run_files if (folder / name).exists())
    if earlier and not overwrite:
        shown = ", ".join(earlier[:4]) + (", ..." if len(earlier) > 4 else "")
        raise OutputFolderError(
            f"holds the outputs of an earlier run ({shown}): name another folder, or pass --overwrite "
            "(overwrite=True) to replace them",
            path=folder,
        )
    with writing(folder, "outputs folder"):
        for name in earlier:
            (folder / name).unlink()
        for leftover in temporary_files(folder, run_files):
            leftover.unlink()
        check_writable(folder)
    check_room(folder, needed_bytes)
    return folder


def prepare_output_file(path: str | os.PathLike[str], needed_bytes: int) -> Path:
    """Check that a one-file output (a merged map) can be written at ``path`` before the work that makes it:
    not a folder, its folder writable (created when missing), room on its disk."""
    path = Path(path)
    if path.is_dir():
        raise OutputFolderError("is a folder: name the file to write", path=path)
    with writing(path.parent, "folder"):
        path.parent.mkdir(parents=True, exist_ok=True)
    check_writable(path.parent)
    check_room(path.parent, needed_bytes)
    return path


def temporary_files(folder: Path, run_files: Iterable[str]) -> list[Path]:
    """The temporary files of ``run_files`` in ``folder`` (left there by a run killed while writing)."""
    return sorted(p for name in run_files for p in folder.glob(f".{name}.*.tmp") if p.is_file())


def check_writable(folder: Path) -> None:
    """A file can be created in ``folder`` (permissions alone do not say: a read-only mount, ACLs, root)."""
    with writing(folder, "outputs folder"):
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-test.", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
