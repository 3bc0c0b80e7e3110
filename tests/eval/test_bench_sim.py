"""The realism benchmark scores KISS-ICP against the simulator's ground truth and against the trajectory file
itself: the file's poses at the frames are found by time, and only their heights differ from the ground truth."""

import numpy as np

from eval.bench.sim import recorded_poses
from odometry.base.pose_files import write_tum_poses
from odometry.datasets import open_sequence


def test_recorded_poses_are_the_files_own_at_each_frame(tmp_path):
    """A level drive whose recorded heights climb 4 m over 60 m (GPS heights a level car cannot drive): the
    file's poses come back at the frames' times, horizontally where the ground truth is, with the file's
    heights, which the road-fitted ground truth does not follow."""
    count = 400
    poses = np.repeat(np.eye(4)[None], count, axis=0)
    poses[:, 0, 3] = np.arange(count) * 1.0
    poses[:, 2, 3] = 1.73 + 4.0 * np.clip((np.arange(count) - 150) / 60.0, 0.0, 1.0)
    path = tmp_path / "climb.tum"
    write_tum_poses(path, np.arange(count) / 10.0, poses)
    start = 20
    seq = open_sequence(f"sim:trajectory?poses={path}&sensor=vlp16&deskewed=1&start={start}&frames=300")
    recorded = recorded_poses(seq, path)
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    expected = np.linalg.inv(poses[start + 1]) @ poses[start + 1 : start + 1 + len(seq)]  # frame i ends at pose i + 1
    assert np.allclose(recorded, expected, atol=1e-9)
    assert np.allclose(recorded[:, :2, 3], gt[:, :2, 3], atol=1e-3)
    assert np.allclose(recorded[:, :3, :3], gt[:, :3, :3], atol=1e-6)
    assert recorded[-1, 2, 3] > 3.9 and abs(gt[-1, 2, 3]) < 1.0  # the climb is the file's alone
