"""NCLT (University of Michigan North Campus Long-Term): ``velodyne_sync`` scans and ground-truth CSV.

URI: ``nclt:ROOT/2012-01-15`` (the date folder holding ``velodyne_sync/``) or ``nclt:ROOT?date=2012-01-15``.
Options: ``gt=FILE`` (default: ``groundtruth_<date>.csv`` in the date folder, its parent, or
``<parent>/ground_truth/``), ``outside=keep|drop``, ``calib=x,y,z,roll,pitch,yaw`` (metres, degrees; the
body -> Velodyne calibration, default below), ``sensor=nclt_hdl32``, ``nonfinite=drop|raise``.

Scans (``velodyne_sync/<utime>.bin``, utime in microseconds): 8-byte little-endian records, x, y, z
``uint16`` (metres = raw * 0.005 - 100), intensity ``uint8``, laser id ``uint8`` (kept as ``Frame.ring``:
the HDL-32E's laser index, in firing order, not sorted by elevation). Intensity stays in NCLT's 0..255 scale.

Frames. NCLT's body and Velodyne frames are z-down (x forward, y right, z down). This reader turns
them z-up by a 180 degree rotation about x, ``FLIP = diag(1, -1, -1)``: a point (x, y, z) becomes
(x, -y, -z), so x keeps NCLT's sign and y changes sign (it then points left). The same flip is applied
to the world frame, so ground truth is ``T_world_lidar = FLIP @ T_world_body @ T_body_velodyne @ FLIP``
in a z-up world whose x axis is NCLT's.

The HDL-32E hangs upside down, and the file's points do not start at its origin: every laser's returns lie
on the cone ``z = tan(a) r + c`` of its data-sheet angle a (-30.67..+10.67 deg about the file's z axis,
which points down) with ``c = -1.03 m`` for all 32 lasers (`OPTICAL_CENTRE`). The reader moves the points
to that optical centre, ``p = FLIP (p_file - OPTICAL_CENTRE)``, and the ground truth with them
(``T_world_lidar @ Trans(FLIP OPTICAL_CENTRE)``), so ranges and spherical coordinates are the sensor's own.
Seen z-up the beams span +30.67..-10.67 deg: the ``nclt_hdl32`` profile (phi offset 59.33 deg).
`file_frame` turns points back into the file's frame (where the MinkUNeXt-SI authors' NCLT code works).

Ground truth (``groundtruth_<date>.csv``, no header): ``utime, x, y, z, roll, pitch, yaw`` in metres and
radians, the body pose in NCLT's local frame with R = Rz(yaw) Ry(pitch) Rx(roll) (the devkit's
``ssc_to_homo``). Rows holding NaN are dropped, the rest sorted by time (a repeated time kept once). Scan
stamps are the file names' utimes and must differ (``0001.bin`` and ``1.bin`` are the same stamp).
Poses are interpolated in SE(3) (slerp + linear) to each scan stamp with
`loopclosure.geometry.interpolate_poses`, never the nearest row. Scans outside the ground-truth time span
are dropped (``outside=drop``, the default when there is ground truth, so that every frame has a pose) or
kept with ``gt_pose=None`` (``outside=keep``; `gt_poses` is then None unless every scan is covered, and
``gt_valid`` says which are).

Calibration: ``T_body_velodyne`` from the NCLT paper and devkit (``x_body_vel``): translation
(0.002, -0.004, -0.957) m, roll/pitch/yaw (0.807, 0.166, -90.703) degrees, same Euler convention, as the
devkit's ``project_vel_to_cam.py`` applies it to ``velodyne_sync`` points. Some third-party tools hold that
``velodyne_sync`` already carries the -90.703 degree yaw and use yaw 0 instead: ``calib=`` switches.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from odometry.base.errors import ConfigError, DataError, FileFormatError
from odometry.base.files import reading
from odometry.base.geometry import interpolate_poses
from odometry.base.sensors import SensorProfile
from odometry.datasets import SequenceURI
from odometry.datasets.common import name_stamps_checked, nonfinite_option, sensor_option
from odometry.frame import FileSequence, Frame, NonFinitePolicy, make_frame

RECORD = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("intensity", "u1"), ("laser", "u1")])
SCALE, OFFSET = 0.005, -100.0
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])
#: x, y, z (m), roll, pitch, yaw (deg) of the Velodyne in the body frame (NCLT paper / devkit x_body_vel).
BODY_VELODYNE_XYZ_RPY_DEG = (0.002, -0.004, -0.957, 0.807, 0.166, -90.703)
#: Where the lasers' beams start, in the file's frame (metres): per-laser cone fits of the 2012-01-15 scan
#: give c = -1.030 +- 0.001 m on every laser, with no x/y offset (residuals of 1-2 mm).
OPTICAL_CENTRE = np.array([0.0, 0.0, -1.03])
#: ``T_file_lidar``: the reader's z-up frame at the optical centre, in the file's frame.
FILE_LIDAR = np.eye(4)
FILE_LIDAR[:3, :3], FILE_LIDAR[:3, 3] = FLIP[:3, :3], OPTICAL_CENTRE

OPTIONS = frozenset({"date", "gt", "outside", "calib", "sensor", "nonfinite"})


def ssc_to_pose(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """NCLT's 6-DoF (x, y, z, roll, pitch, yaw in radians) to 4x4 poses; rows of a stack or one pose."""
    xyz, rpy = np.atleast_2d(xyz), np.atleast_2d(rpy)
    poses = np.repeat(np.eye(4)[None], len(xyz), axis=0)
    # Extrinsic x-y-z Euler angles: R = Rz(yaw) @ Ry(pitch) @ Rx(roll), as the devkit's ssc_to_homo.
    poses[:, :3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    poses[:, :3, 3] = xyz
    return poses


def body_to_velodyne(xyz_rpy_deg: tuple[float, ...] = BODY_VELODYNE_XYZ_RPY_DEG) -> np.ndarray:
    """``T_body_velodyne`` in NCLT's z-down frames."""
    values = np.asarray(xyz_rpy_deg, dtype=np.float64)
    return ssc_to_pose(values[:3], np.radians(values[3:]))[0]


def read_nclt_scan(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (N, 3) float64 z-up about the optical centre, intensity (N,) uint8, laser id (N,) uint8) of a
    velodyne_sync file."""
    path = Path(path)
    if not path.is_file():
        raise DataError("scan file does not exist", path=path)
    size = path.stat().st_size
    if size % RECORD.itemsize:
        raise FileFormatError(
            f"size {size} bytes is not a multiple of the {RECORD.itemsize}-byte NCLT record: truncated?", path=path
        )
    with reading(path, "scan file"):
        records = np.fromfile(path, dtype=RECORD)
    raw = np.column_stack([records["x"], records["y"], records["z"]]).astype(np.float64) * SCALE + OFFSET
    return (raw - OPTICAL_CENTRE) @ FLIP[:3, :3].T, records["intensity"], records["laser"]


def file_frame(points: np.ndarray) -> np.ndarray:
    """Reader points (z-up, about the optical centre) in the velodyne_sync file's own z-down frame."""
    return np.asarray(points, dtype=np.float64) @ FILE_LIDAR[:3, :3].T + FILE_LIDAR[:3, 3]


def read_nclt_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps in seconds, ``T_world_body`` poses in NCLT's z-down frames) with NaN rows dropped."""
    path = Path(path)
    if not path.is_file():
        raise DataError("ground-truth file does not exist", path=path)
    try:
        table = np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise FileFormatError(f"not an NCLT ground-truth CSV: {err}", path=path) from None
    if table.shape[1] != 7:
        raise FileFormatError(f"{table.shape[1]} columns, expected utime,x,y,z,roll,pitch,yaw", path=path)
    table = table[np.isfinite(table).all(axis=1)]
    if len(table) == 0:
        raise FileFormatError("no finite ground-truth row", path=path)
    table = table[np.argsort(table[:, 0], kind="stable")]
    table = table[np.concatenate([[True], np.diff(table[:, 0]) > 0])]
    return table[:, 0] * 1e-6, ssc_to_pose(table[:, 1:4], table[:, 4:7])


def lidar_groundtruth(
    gt_stamps: np.ndarray, body_poses: np.ndarray, scan_stamps: np.ndarray, t_body_velodyne: np.ndarray
) -> np.ndarray:
    """z-up ``T_world_lidar`` (the reader's frame at the optical centre) at the scan stamps, by SE(3)
    interpolation of the body poses."""
    body = interpolate_poses(gt_stamps, body_poses, scan_stamps)
    return FLIP @ body @ t_body_velodyne @ FILE_LIDAR


def calib_option(uri: SequenceURI) -> np.ndarray:
    text = uri.option("calib")
    if not text:
        return body_to_velodyne()
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 6:
        raise ConfigError(f"calib={text!r} in {uri.text!r}: expected x,y,z,roll,pitch,yaw (m, deg)")
    return body_to_velodyne(values)


class NcltSequence(FileSequence):
    def __init__(
        self,
        scan_files: list[Path],
        sensor: SensorProfile,
        name: str,
        gt: np.ndarray | None = None,
        gt_valid: np.ndarray | None = None,
        nonfinite: NonFinitePolicy = "drop",
    ):
        self.files = scan_files
        self.sensor = sensor
        self.name = name
        self._stamps = name_stamps_checked(np.asarray([int(p.stem) * 1e-6 for p in scan_files]), scan_files)
        self._gt = gt
        self.gt_valid = np.ones(len(scan_files), bool) if gt_valid is None else gt_valid
        self.nonfinite = nonfinite

    @property
    def gt_poses(self) -> np.ndarray | None:
        if self._gt is None or not self.gt_valid.all():
            return None
        return self._gt

    def _load(self, index: int) -> Frame:
        path = self.files[index]
        points, intensity, laser = read_nclt_scan(path)
        has_gt = self._gt is not None and self.gt_valid[index]
        return make_frame(
            points,
            intensity,
            stamp=self._stamps[index],
            gt_pose=self._gt[index] if has_gt else None,
            index=index,
            ring=laser,
            source=path,
            nonfinite=self.nonfinite,
        )


def _find_groundtruth(date_dir: Path) -> Path | None:
    name = f"groundtruth_{date_dir.name}.csv"
    candidates = [date_dir / name, date_dir.parent / name, date_dir.parent / "ground_truth" / name]
    return next((p for p in candidates if p.is_file()), None)


def open_nclt(uri: SequenceURI) -> NcltSequence:
    root = Path(uri.path).expanduser()
    date = uri.option("date")
    date_dir = root / date if date else root
    scan_dir = date_dir / "velodyne_sync"
    if not scan_dir.is_dir():
        raise DataError("no velodyne_sync/ folder in the NCLT date folder", path=date_dir)
    scan_files = [p for p in scan_dir.glob("*.bin") if p.stem.isdigit()]
    scan_files.sort(key=lambda p: int(p.stem))
    if not scan_files:
        raise DataError("velodyne_sync/ holds no <utime>.bin scan", path=scan_dir)
    outside = uri.option("outside", "drop")
    if outside not in {"keep", "drop"}:
        raise ConfigError(f"outside={outside!r} in {uri.text!r}: expected keep or drop")
    gt_file = Path(uri.option("gt")).expanduser() if uri.option("gt") else _find_groundtruth(date_dir)
    sensor, name, policy = sensor_option(uri, "nclt_hdl32"), f"nclt-{date_dir.name}", nonfinite_option(uri)
    if gt_file is None:
        return NcltSequence(scan_files, sensor, name, nonfinite=policy)

    gt_stamps, body_poses = read_nclt_groundtruth(gt_file)
    scan_stamps = np.asarray([int(p.stem) * 1e-6 for p in scan_files])
    valid = (scan_stamps >= gt_stamps[0]) & (scan_stamps <= gt_stamps[-1])
    if outside == "drop":
        scan_files = [p for p, ok in zip(scan_files, valid, strict=True) if ok]
        if not scan_files:
            raise DataError("no scan inside the ground-truth time span", path=gt_file)
        scan_stamps, valid = scan_stamps[valid], valid[valid]
    gt = lidar_groundtruth(gt_stamps, body_poses, scan_stamps, calib_option(uri))
    return NcltSequence(scan_files, sensor, name, gt, valid, policy)
