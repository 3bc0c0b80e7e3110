"""The base layer every other layer builds on; it imports nothing of ``odometry``'s other modules, of
``loopclosure`` or of ``eval``.

- `errors`: the exception hierarchy (public name: `loopclosure.errors`);
- `geometry`: SE(3) helpers; `pose_files`: KITTI / TUM trajectory files;
- `trajectory_metrics`: ATE, RPE and the KITTI devkit segment error, and `trajectory_figures`, the one set of
  trajectory figures every summary and report uses;
- `loop_truth`: the one definition of a true loop (its relative pose agrees with the ground truth's);
- `trajectory_plot`: the one trajectory figure (trajectory.png, reports, comparisons), a colour per role;
- `sensors`: LiDAR sensor profiles; `config`: `YamlConfig`, the base of every typed configuration;
- `files`: atomic writing and the JSON writer; `progress`: the progress bar.
"""
