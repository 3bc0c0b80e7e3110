"""The LiDAR simulator: realistic spinning sensors ray-cast in procedural towns (``sim:`` URIs).

``open_sequence("sim:town?seed=1&sensor=hdl64")`` gives a `SimSequence`; see `odometry.sim.scenarios` for
the scenarios and options, `export_kitti` to write one to disk in the KITTI odometry layout.
"""

from odometry.sim.export import export_kitti
from odometry.sim.scenarios import OPTIONS
from odometry.sim.sequence import SimSequence, open_sessions, open_sim

__all__ = ["OPTIONS", "SimSequence", "export_kitti", "open_sessions", "open_sim"]
