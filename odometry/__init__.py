"""Layer 0: frames, sequences, sequence readers, the LiDAR simulator and the KISS-ICP front end."""

from odometry.datasets import open_sequence
from odometry.frame import Frame, Sequence, make_frame
from odometry.sensors import SENSORS, SensorProfile, get_sensor

__all__ = ["SENSORS", "Frame", "Sequence", "SensorProfile", "get_sensor", "make_frame", "open_sequence"]
