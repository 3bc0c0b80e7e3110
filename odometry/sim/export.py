"""Write a sequence in the KITTI odometry layout, for tools that read KITTI (kiss_icp_pipeline, kiss_slam_pipeline,
map_closure_pipeline, our own ``kitti:`` reader):

    OUT/sequences/XX/velodyne/000000.bin   float32 x, y, z, intensity per point
    OUT/sequences/XX/calib.txt             P0..P3 and Tr (velodyne -> cam0) of KITTI sequence 00
    OUT/sequences/XX/times.txt             one stamp per scan (seconds)
    OUT/poses/XX.txt                       ground truth in the cam0 frame, first pose the identity

Intensity is divided by the sensor's ``intensity_max`` and clipped to [0, 1], the scale KITTI consumers
expect. The LiDAR poses are written as cam0 poses ``Tr @ inv(L_0) @ L_k @ inv(Tr)``, so that the ``kitti:``
reader's ``inv(Tr) @ P @ Tr`` gives back the LiDAR poses relative to the first one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odometry.base.errors import DataError
from odometry.base.files import atomic_write
from odometry.base.geometry import invert
from odometry.base.pose_files import write_kitti_poses
from odometry.base.progress import progress_bar
from odometry.frame import Sequence

#: velodyne -> cam0 of KITTI odometry sequence 00 (as published; its rotation is orthonormal to 1e-7 only).
_KITTI_00_TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _orthonormalised(tr: np.ndarray) -> np.ndarray:
    """The nearest exact rigid transform: readers invert Tr by transposing its rotation."""
    u, _, vt = np.linalg.svd(tr[:3, :3])
    out = tr.copy()
    out[:3, :3] = u @ vt
    return out


KITTI_TR = _orthonormalised(_KITTI_00_TR)
_P0 = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]])
_BASELINE_PX = (0.0, -386.1448, 45.38225, -337.2877)


def calib_text(tr: np.ndarray = KITTI_TR) -> str:
    lines = []
    for k, shift in enumerate(_BASELINE_PX):
        p = _P0.copy()
        p[0, 3] = shift
        lines.append(f"P{k}: " + " ".join(f"{v:.12e}" for v in p.ravel()))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in tr[:3].ravel()))
    return "\n".join(lines) + "\n"


#: Frames a worker of a parallel export renders per task (small enough to balance, large enough to be cheap).
EXPORT_CHUNK = 16


def write_scan(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    records = np.column_stack([points, intensity]).astype(np.float32)
    with atomic_write(path, "wb") as handle:
        handle.write(records.tobytes())


def export_kitti(
    sequence: Sequence, out_dir: str | Path, seq: str = "00", progress: bool = True, workers: int = 1
) -> Path:
    """Write ``sequence`` under ``out_dir`` (see the module docstring); returns the sequence folder.

    ``workers`` > 1 renders the scans in that many processes, each opening the sequence again from its
    ``uri`` (a simulated frame renders the same in any process, `odometry.sim.sequence`); each builds the
    world once. A sequence without a ``uri`` is written in this process.
    """
    out_dir = Path(out_dir)
    seq_dir = out_dir / "sequences" / seq
    velodyne = seq_dir / "velodyne"
    velodyne.mkdir(parents=True, exist_ok=True)
    with progress_bar(transient=not progress) as bar:
        task = bar.add_task(f"export {sequence.name}", total=len(sequence), unit="scans", visible=progress)
        if workers > 1 and sequence.uri:
            _write_scans_in_processes(sequence.uri, velodyne, len(sequence), workers, lambda n: bar.advance(task, n))
        else:
            for k in range(len(sequence)):
                _write_frame(sequence, k, velodyne)
                bar.advance(task)
    with atomic_write(seq_dir / "calib.txt") as handle:
        handle.write(calib_text())
    with atomic_write(seq_dir / "times.txt") as handle:
        np.savetxt(handle, sequence.stamps, fmt="%.6f")
    poses = sequence.gt_poses
    if poses is not None:
        if len(poses) != len(sequence):
            raise DataError(f"{len(poses)} ground-truth poses for {len(sequence)} scans", path=seq_dir)
        lidar = invert(poses[0]) @ poses
        write_kitti_poses(out_dir / "poses" / f"{seq}.txt", KITTI_TR @ lidar @ invert(KITTI_TR))
    return seq_dir


def _write_frame(sequence: Sequence, k: int, velodyne: Path) -> None:
    frame = sequence[k]
    scale = float(sequence.sensor.intensity_max)
    intensity = np.zeros(len(frame)) if frame.intensity is None else frame.intensity / scale
    write_scan(velodyne / f"{k:06d}.bin", frame.points, np.clip(intensity, 0.0, 1.0))


def _write_scans_in_processes(uri: str, velodyne: Path, count: int, workers: int, advance) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    size = min(EXPORT_CHUNK, -(-count // workers))
    chunks = [range(start, min(start + size, count)) for start in range(0, count, size)]
    context = multiprocessing.get_context("spawn")  # embree and BLAS threads do not survive a fork
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = [pool.submit(_write_chunk, uri, str(velodyne), chunk.start, chunk.stop) for chunk in chunks]
        for future in as_completed(futures):
            advance(future.result())


def _write_chunk(uri: str, velodyne: str, start: int, stop: int) -> int:
    """Render frames ``start..stop-1`` of ``uri`` (the worker keeps the world it built for the next chunk)."""
    from odometry.datasets import open_sequence

    sequence = open_sequence(uri)
    for k in range(start, stop):
        _write_frame(sequence, k, Path(velodyne))
    return stop - start
