"""The KITTI-layout copy of a sequence that the baselines read."""

from __future__ import annotations

import shutil
from pathlib import Path

from odometry.base.files import atomic_write
from odometry.base.pose_files import read_kitti_poses
from odometry.datasets import open_sequence, parse_uri

#: Written next to an export: the URI it holds (and a simulator's render version).
SOURCE_FILE = "source_uri.txt"


def kitti_layout(uri: str, work_dir: Path, workers: int = 1) -> tuple[Path, str]:
    """(dataset root holding ``sequences/<seq>`` and ``poses/<seq>.txt``, sequence id) for ``uri``.

    A ``kitti:`` URI is used in place; anything else is exported into ``work_dir/kitti`` with
    `odometry.sim.export_kitti` (rendering in ``workers`` processes), reused only when `SOURCE_FILE` there names
    the same URI and, for a simulated sequence, the same render version (a changed simulator renders other
    scans from the same URI).
    """
    parsed = parse_uri(uri)
    if parsed.scheme == "kitti":
        seq = parsed.option("seq")
        root = Path(parsed.path).expanduser()
        if seq is None:  # kitti:ROOT/sequences/NN
            return root.parent.parent, root.name
        return root, f"{int(seq):02d}" if seq.isdigit() else seq
    root = work_dir / "kitti"
    source = root / SOURCE_FILE
    sequence = open_sequence(uri)
    version = getattr(sequence, "render_version", None)
    identity = uri if version is None else f"{uri}\nrender {version}"
    # A folder exported from another URI or simulator would silently score the baselines on the wrong scans.
    if not (
        source.is_file() and source.read_text().strip() == identity and (root / "sequences/00/times.txt").is_file()
    ):
        from odometry.sim import export_kitti

        if root.exists():
            shutil.rmtree(root)
        export_kitti(sequence, root, seq="00", workers=workers)
        with atomic_write(source) as handle:  # last, so an interrupted export is redone
            handle.write(identity + "\n")
    return root, "00"


def kitti_ground_truth(root: Path, seq: str):
    """The camera-frame ground truth of the export (what the tools' KITTI poses compare with), or None."""
    path = root / "poses" / f"{seq}.txt"
    return read_kitti_poses(path) if path.is_file() else None
