"""The paper's Recall@1 / Recall@1% tables from datasets on disk.

- Training results (paper tables "results-1percent" / "results-1"): USyd and Oxford, cross-session
  PointNetVLAD protocol, one column per model.
- KITTI generalisation ("generalization-kitti"): sequence 00, first 170 s as database.
- NCLT and ARVC generalisation ("generalization-others").

Query sets: Oxford uses the benchmark's four +-150 m test boxes P1-P4 (northing, easting). The test squares
of USyd and the boxes of NCLT (P21-P24) and ARVC (P12-P15) are not published with coordinates here; pass
them with ``boxes`` (``{"usyd": [[northing, easting, half_width], ...], ...}``), else every scan is a query
(said in the table notes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.protocols.describe import describe_sequence, descriptor_ranker
from eval.protocols.kitti import KittiProtocol, evaluate_kitti, kitti_split
from eval.protocols.pnv import PAPER_RADII, Run, evaluate_runs
from odometry.base.errors import DataError

#: PointNetVLAD Oxford test boxes (northing, easting), +-150 m.
OXFORD_BOXES: tuple[tuple[float, float, float], ...] = (
    (5735712.768124, 620084.402381, 150.0),
    (5735611.299219, 620540.270327, 150.0),
    (5735237.358209, 620543.094379, 150.0),
    (5734749.303802, 619932.693364, 150.0),
)
#: The 23 Oxford runs (indices into the sorted run folders) of the PointNetVLAD evaluation (spec D.4).
OXFORD_RUNS: tuple[int, ...] = (5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 22, 24, 31, 32, 33, 38, 39, 43, 44)
#: The NCLT dates of the SI evaluation (spec D.4).
NCLT_DATES: tuple[str, ...] = ("2012-03-17", "2012-05-26", "2012-06-15", "2012-08-20", "2012-09-28", "2012-10-28")


def in_boxes(positions: np.ndarray, boxes) -> np.ndarray:
    """Scans strictly inside any (northing, easting, half-width) box."""
    inside = np.zeros(len(positions), dtype=bool)
    for north, east, half in boxes:
        inside |= (np.abs(positions[:, 0] - north) < half) & (np.abs(positions[:, 1] - east) < half)
    return inside


def _run_dirs(root: Path, pattern: str) -> list[Path]:
    base = root / "runs" if (root / "runs").is_dir() else root
    found = sorted(p for p in base.glob(pattern) if p.is_dir())
    if not found:
        raise DataError(f"no run folder matching {pattern!r}", path=base)
    return found


def dataset_uris(name: str, root: Path) -> list[str]:
    """The sequence URIs of one dataset's evaluation runs."""
    if name == "oxford":
        runs = _run_dirs(root, "*")
        return [f"pnv:{runs[i]}" for i in OXFORD_RUNS if i < len(runs)]
    if name == "usyd":
        return [f"usyd:{p}" for p in _run_dirs(root / "weeks" if (root / "weeks").is_dir() else root, "output_week*")]
    if name == "nclt":
        return [f"nclt:{root / d}" for d in NCLT_DATES if (root / d).is_dir()]
    if name == "arvc":
        runs = _run_dirs(root, "*")
        return [f"arvc:{p}" for p in runs[1:-1]] if len(runs) > 2 else [f"arvc:{p}" for p in runs]
    raise DataError(f"unknown dataset {name!r}")


@dataclass
class TableCell:
    recall_at_1: float
    recall_at_1_percent: float
    note: str = ""


@dataclass
class PaperTables:
    training: dict[str, dict[str, TableCell]] = field(default_factory=dict)  # dataset -> model -> cell
    kitti: dict[str, TableCell] = field(default_factory=dict)  # model -> cell
    others: dict[tuple[str, str], TableCell] = field(default_factory=dict)  # (model, dataset) -> cell

    def as_dict(self) -> dict:
        def cell(c: TableCell) -> dict:
            return {"recall_at_1": c.recall_at_1, "recall_at_1_percent": c.recall_at_1_percent, "note": c.note}

        return {
            "training": {d: {m: cell(c) for m, c in row.items()} for d, row in self.training.items()},
            "kitti": {m: cell(c) for m, c in self.kitti.items()},
            "generalisation": {f"{m} -> {d}": cell(c) for (m, d), c in self.others.items()},
        }


def cross_session_cell(name: str, root: Path, descriptor, boxes, every: int) -> TableCell:
    from odometry.datasets import open_sequence

    runs, note = [], ""
    chosen_boxes = OXFORD_BOXES if name == "oxford" else boxes.get(name)
    if chosen_boxes is None:
        note = "no test boxes given: every scan is a query"
    for uri in dataset_uris(name, root):
        sequence = open_sequence(uri)
        indices = np.arange(0, len(sequence), every)
        positions = sequence.positions[indices]
        mask = in_boxes(positions, chosen_boxes) if chosen_boxes is not None else None
        runs.append(Run(sequence.name, describe_sequence(sequence, descriptor, indices), positions, mask))
    result = evaluate_runs(runs, PAPER_RADII[name], ranker=descriptor_ranker(descriptor))
    return TableCell(result.recall_at_1, result.one_percent, note)


def kitti_cell(root: Path, descriptor) -> TableCell:
    from odometry.datasets import open_sequence

    sequence = open_sequence(f"kitti:{root}?seq=00")
    if sequence.positions is None:
        raise DataError("KITTI sequence 00 has no ground-truth poses (poses/00.txt)", path=root)
    database, queries = kitti_split(sequence.stamps, sequence.positions, KittiProtocol())
    result = evaluate_kitti(
        describe_sequence(sequence, descriptor, database),
        describe_sequence(sequence, descriptor, queries),
        sequence.positions[database],
        sequence.positions[queries],
        KittiProtocol.radius,
        descriptor_ranker(descriptor),
    )
    return TableCell(result.recall_at_1, result.one_percent, f"{result.evaluated} of {len(queries)} queries evaluated")


def paper_tables(
    models: dict[str, Callable[[], object]],
    roots: dict[str, Path],
    boxes: dict | None = None,
    every: int = 1,
) -> PaperTables:
    """Every table for which a dataset root is given; ``models`` maps a label ("USyd") to a descriptor factory."""
    boxes = boxes or {}
    tables = PaperTables()
    for label, factory in models.items():
        descriptor = factory()
        for name in ("usyd", "oxford"):
            if name in roots:
                tables.training.setdefault(name, {})[label] = cross_session_cell(
                    name, roots[name], descriptor, boxes, every
                )
        if "kitti" in roots:
            tables.kitti[label] = kitti_cell(roots["kitti"], descriptor)
        for name in ("nclt", "arvc"):
            if name in roots:
                tables.others[(label, name)] = cross_session_cell(name, roots[name], descriptor, boxes, every)
    return tables


__all__ = ["NCLT_DATES", "OXFORD_BOXES", "OXFORD_RUNS", "PaperTables", "dataset_uris", "in_boxes", "paper_tables"]
