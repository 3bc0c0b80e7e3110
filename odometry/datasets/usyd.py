"""USyd Campus as released with MinkLoc3D-SI: one VLP-16 scan every 5 m, float32 x,y,z,intensity.

Layout (one week = one sequence)::

    USyd/weeks/output_weekNN/pointclouds_with_locations_5m/<timestamp>.bin
    USyd/weeks/output_weekNN/pointcloud_locations_5m_week_NN.csv      (timestamp,northing,easting)

URI: ``usyd:ROOT?week=NN`` (ROOT is ``USyd/weeks`` or ``USyd``) or ``usyd:ROOT/output_weekNN``. Options:
``csv=FILE`` (default: the ``pointcloud_locations*.csv`` of the week folder, or of the scan folder),
``submaps=pointclouds_with_locations_5m``, ``sensor=vlp16``, ``nonfinite=drop|raise``.

File-name timestamps are epoch stamps whose unit (s, ms, us, ns) is told by magnitude; positions come
from the CSV (see `odometry.datasets.located`); there is no ground-truth orientation. The release's
intensity is the reflectivity scaled to [0, 1] by the sensor's maximum (MinkLoc3D-SI issue #1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odometry.base.errors import DataError
from odometry.datasets import SequenceURI
from odometry.datasets.common import nonfinite_option, sensor_option
from odometry.datasets.located import LocatedScanSequence, read_locations

SCAN_FOLDER = "pointclouds_with_locations_5m"

OPTIONS = frozenset({"week", "csv", "submaps", "sensor", "nonfinite"})


def find_week(root: Path, week: str | None) -> Path:
    if week is None:
        return root
    base = root / "weeks" if (root / "weeks").is_dir() else root
    folder = base / f"output_week{int(week) if week.isdigit() else week}"
    if not folder.is_dir() and week.isdigit():
        folder = base / f"output_week{int(week):02d}"
    if not folder.is_dir():
        raise DataError(f"week {week} not found (expected output_week{week}/)", path=base)
    return folder


def find_csv(week_dir: Path, scan_dir: Path) -> Path:
    for folder in (week_dir, scan_dir):
        found = sorted(folder.glob("pointcloud_locations*.csv"))
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            raise DataError(f"several location CSVs ({', '.join(p.name for p in found)}); pick with csv=", path=folder)
    raise DataError("no pointcloud_locations*.csv in the week folder; name it with csv=", path=week_dir)


def open_usyd(uri: SequenceURI) -> LocatedScanSequence:
    week_dir = find_week(Path(uri.path).expanduser(), uri.option("week"))
    scan_dir = week_dir / uri.option("submaps", SCAN_FOLDER)
    if not scan_dir.is_dir():
        raise DataError(f"no {scan_dir.name}/ scan folder", path=week_dir)
    csv_path = Path(uri.option("csv")).expanduser() if uri.option("csv") else find_csv(week_dir, scan_dir)
    files, stamps, positions = read_locations(csv_path, scan_dir)
    return LocatedScanSequence(
        files,
        stamps,
        positions,
        sensor_option(uri, "vlp16"),
        name=f"usyd-{week_dir.name.removeprefix('output_')}",
        dtype=np.float32,
        columns=4,
        nonfinite=nonfinite_option(uri),
    )
