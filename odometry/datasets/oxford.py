"""Oxford RobotCar submaps of the PointNetVLAD benchmark, and MinkLoc3D-SI's IntensityOxford.

Layout (one run = one sequence)::

    ROOT/<run>/pointcloud_20m/<timestamp>.bin            (test submaps; also pointcloud_20m_10overlap/ ...)
    ROOT/<run>/pointcloud_locations_20m.csv              (timestamp,northing,easting; _10overlap for the other)
    IntensityOxford/runs/<run>/pointcloud_20m/...        (the same with x,y,z,intensity)

URI: ``pnv:ROOT?run=<run>`` (ROOT holds the runs, directly or under ``runs/``; ``run=`` may be the run's
position in the sorted list) or ``pnv:ROOT/<run>``; ``oxford:`` is the same reader. Options:

- ``submaps=pointcloud_20m``: the submap folder (default ``pointcloud_20m``, else the only ``pointcloud_*``).
- ``csv=FILE``: the location CSV (default ``pointcloud_locations_<suffix>.csv`` of the run).
- ``columns=3|4``: float64 values per point (default 4 when the path names IntensityOxford, else 3: the
  PointNetVLAD benchmark stores x,y,z only, ground removed and normalised to [-1, 1]).
- ``sensor=oxford`` (the accumulated 2-D LMS-151 profile), ``nonfinite=drop|raise``.

Timestamps are microseconds (as file names and in the CSV); positions come from the CSV (see
`odometry.datasets.located`). There are no ground-truth orientations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odometry.base.errors import ConfigError, DataError, FileFormatError
from odometry.datasets import SequenceURI
from odometry.datasets.common import int_option, nonfinite_option, sensor_option
from odometry.datasets.located import LocatedScanSequence, read_locations

#: Points per submap in the PointNetVLAD benchmark and IntensityOxford.
SUBMAP_POINTS = 4096

OPTIONS = frozenset({"run", "submaps", "csv", "columns", "sensor", "nonfinite"})


def find_run(root: Path, run: str | None) -> Path:
    if run is None:
        return root
    base = root / "runs" if (root / "runs").is_dir() else root
    if (base / run).is_dir():
        return base / run
    if run.isdigit():
        runs = sorted(p for p in base.iterdir() if p.is_dir())
        if int(run) < len(runs):
            return runs[int(run)]
    raise DataError(f"run {run!r} not found", path=base)


def find_submaps(run_dir: Path, name: str | None) -> Path:
    if name is not None:
        folder = run_dir / name
        if not folder.is_dir():
            raise DataError(f"no submap folder {name!r} in the run", path=run_dir)
        return folder
    if (run_dir / "pointcloud_20m").is_dir():
        return run_dir / "pointcloud_20m"
    folders = sorted(p for p in run_dir.glob("pointcloud_*") if p.is_dir())
    if len(folders) != 1:
        found = ", ".join(p.name for p in folders) or "none"
        raise DataError(f"cannot tell the submap folder (found: {found}); name it with submaps=", path=run_dir)
    return folders[0]


def find_location_csv(run_dir: Path, submaps: Path) -> Path:
    suffix = submaps.name.removeprefix("pointcloud_")
    candidates = [run_dir / f"pointcloud_locations_{suffix}.csv", run_dir / f"pointcloud_centroids_{suffix}.csv"]
    found = next((p for p in candidates if p.is_file()), None)
    if found is None:
        raise DataError(f"no location CSV {candidates[0].name} for {submaps.name}/; name it with csv=", path=run_dir)
    return found


def check_columns(path: Path, columns: int) -> None:
    """Both layouts are float64, so a N x 3 file often also divides into N x 4 records: use the benchmark's
    fixed submap size (4,096 points) to catch the wrong ``columns=`` instead of returning mixed-up values."""
    size, other = path.stat().st_size, 7 - columns
    if size != SUBMAP_POINTS * 8 * columns and size == SUBMAP_POINTS * 8 * other:
        raise FileFormatError(
            f"holds {SUBMAP_POINTS} points of {other} float64 values, not {columns}: use columns={other}", path=path
        )


def open_pnv(uri: SequenceURI) -> LocatedScanSequence:
    root = Path(uri.path).expanduser()
    run_dir = find_run(root, uri.option("run"))
    if not run_dir.is_dir():
        raise DataError("run folder does not exist", path=run_dir)
    submaps = find_submaps(run_dir, uri.option("submaps"))
    csv_path = Path(uri.option("csv")).expanduser() if uri.option("csv") else find_location_csv(run_dir, submaps)
    files, stamps, positions = read_locations(csv_path, submaps)
    columns = int_option(uri, "columns", 4 if "intensityoxford" in str(run_dir).lower() else 3)
    if columns not in (3, 4):
        raise ConfigError(f"columns={columns} in {uri.text!r}: expected 3 or 4")
    check_columns(files[0], columns)
    return LocatedScanSequence(
        files,
        stamps,
        positions,
        sensor_option(uri, "oxford"),
        name=f"oxford-{run_dir.name}",
        dtype=np.float64,
        columns=columns,
        nonfinite=nonfinite_option(uri),
    )
