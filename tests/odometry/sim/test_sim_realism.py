"""A short realism check: KISS-ICP tracks a simulated HDL-64E drive without diverging, and not perfectly.

The full check (KITTI segment error on the whole town between 0.3 % and 3 %) is `python -m eval.bench.sim`.
"""

import numpy as np
from kiss_icp.config import load_config
from kiss_icp.kiss_icp import KissICP

from odometry.datasets import open_sequence


def test_kiss_icp_tracks_a_short_simulated_drive():
    seq = open_sequence("sim:town?seed=2&length_m=40&frames=50&sensor=hdl64")
    config = load_config(None)
    config.data.max_range = seq.sensor.max_range
    config.data.min_range = seq.sensor.min_range
    config.mapping.voxel_size = seq.sensor.max_range / 100.0
    odometry = KissICP(config)
    estimates = []
    for frame in seq:
        odometry.register_frame(frame.points, frame.times)
        estimates.append(odometry.last_pose.copy())
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    error = np.linalg.norm(np.asarray(estimates)[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert seq.path_length() > 15
    assert error.max() < 0.02 * seq.path_length() + 0.3  # tracked: no jump, no divergence
    assert error[-1] > 0.005  # but not exact: noise, calibration errors and motion distortion are there
