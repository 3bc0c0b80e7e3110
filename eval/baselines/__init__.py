"""External SLAM baselines (kiss-slam 0.0.2, map_closures 2.2.0) run in their own virtual environment.

They pin numpy < 2.3 and need open3d >= 0.19 (and the Debian ``libusb-1.0-0`` library), which this project's
environment cannot hold, so `venv.ensure_venv` creates ``~/.cache/loopclosure/baselines-venv`` on demand
(``pip install -c constraints.txt``; see `venv.PACKAGES` for the pins and why pillow and matplotlib are there).
Each runner exports the sequence to the KITTI layout (`export.kitti_layout`), runs the tool's command as a
subprocess and parses what it wrote into a `BaselineResult`; when the environment cannot be made or the tool
fails, the result is *skipped* with the reason instead of raising.
"""

from eval.baselines.common import BaselineResult, BaselineUnavailable

__all__ = ["BaselineResult", "BaselineUnavailable"]
