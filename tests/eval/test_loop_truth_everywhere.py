"""One definition of a true loop: the run's summary and the evaluation of its loops.csv agree loop by loop."""

import numpy as np

from eval.metrics.loops import score_closures
from eval.runfiles import read_loops_csv
from loopclosure.slam.outputs import write_loops_csv
from loopclosure.slam.summary import accepted_loop_truth
from loopclosure.types import LoopConstraint
from odometry.base.geometry import invert, yaw_pose


def _constraint(query_id, match_id, relative, accepted=True):
    return LoopConstraint(query_id, match_id, relative, np.eye(6), 0.2, 0.05, 0.8, 0.0, accepted, "accepted")


def test_summary_and_evaluation_judge_the_same_loops_alike(tmp_path):
    # Out on the right lane, back on the left one, 5 m over: keyframes every 5 frames.
    out = [yaw_pose(0.0, [x, 0.0, 0.0]) for x in range(100)]
    back = [yaw_pose(np.pi, [x, 5.0, 0.0]) for x in range(100, -1, -1)]
    gt = np.stack(out + back)
    keyframe_frames = list(range(0, len(gt), 5))
    rng = np.random.default_rng(1)
    constraints = []
    for query_id in range(22, len(keyframe_frames)):
        q = keyframe_frames[query_id]
        match_id = (200 - q) // 5  # the same x on the other lane, 5 m away and turned round
        truth = invert(gt[keyframe_frames[match_id]]) @ gt[q]
        error = yaw_pose(rng.normal(0, 0.04), rng.normal(0, [0.6, 0.6, 0.0]))  # some within 1 m / 5 deg, some not
        constraints.append(_constraint(query_id, match_id, truth @ error, accepted=query_id % 4 != 0))
    accepted = [c for c in constraints if c.accepted]
    summary_truth = accepted_loop_truth(gt, accepted, keyframe_frames)
    assert 0 < summary_truth.false_count < len(accepted)
    assert np.all(summary_truth.gt_distance_m >= 5.0)  # none is "near": truth is the relative pose alone

    write_loops_csv(tmp_path / "loops.csv", constraints, keyframe_frames)
    table = read_loops_csv(tmp_path / "loops.csv")
    scores = score_closures(gt, *table.accepted_loops())
    assert scores["accepted"] == len(accepted)
    assert scores["false"] == summary_truth.false_count and scores["true"] == int(summary_truth.true.sum())
