"""The g2o file of a pose graph: ``VERTEX_SE3:QUAT`` per keyframe, ``EDGE_SE3:QUAT`` per odometry or loop
factor and ``EDGE_SE3_PRIOR`` per prior (a line ``gtsam.readG2o`` skips; gravity factors have no g2o edge and are left
out), information in g2o's
translation-first order, full precision, written atomically."""

from __future__ import annotations

import os

import numpy as np
from scipy.spatial.transform import Rotation

from loopclosure.posegraph import PoseGraph
from odometry.base.files import atomic_write

#: GTSAM's rotation-first tangent order -> g2o's translation-first one.
G2O_ORDER = [3, 4, 5, 0, 1, 2]


def write_g2o(path: str | os.PathLike[str], graph: PoseGraph) -> None:
    """The graph's current estimate and its active factors, the priors included."""
    poses = graph.poses()
    with atomic_write(path) as handle:
        for id in sorted(poses):
            handle.write(f"VERTEX_SE3:QUAT {id} {_pose(poses[id])}\n")
        for f in graph.active_factors:
            if f.kind == "gravity":  # g2o has no attitude edge
                continue
            info = _information(f.information)
            if f.kind == "prior":
                handle.write(f"EDGE_SE3_PRIOR {f.i} 0 {_pose(f.T)} {info}\n")
            else:
                handle.write(f"EDGE_SE3:QUAT {f.i} {f.j} {_pose(f.T)} {info}\n")


def _pose(T: np.ndarray) -> str:
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
    values = [*T[:3, 3], qx, qy, qz, qw]
    return " ".join(f"{v:.17g}" for v in values)


def _information(information: np.ndarray) -> str:
    info = information[np.ix_(G2O_ORDER, G2O_ORDER)]
    return " ".join(f"{info[r, c]:.17g}" for r in range(6) for c in range(r, 6))
