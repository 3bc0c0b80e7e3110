"""Metrics: loop detection (`loops`) and what perfect loops would gain on a route (`loop_bound`).

Trajectory error (ATE, RPE, KITTI segment error) lives in the base layer, `odometry.base.trajectory_metrics`, and
retrieval recall in the loop-closure core, `loopclosure.recall`, so that the SLAM summary and training share
them with the evaluation.
"""
