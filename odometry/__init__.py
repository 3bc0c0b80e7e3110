"""Layer 0: frames, sequences, sequence readers, the LiDAR simulator and the KISS-ICP front end."""

from loopclosure.sensors import SENSORS, SensorProfile, get_sensor
from odometry.datasets import open_sequence
from odometry.frame import Frame, Sequence, make_frame

__all__ = ["SENSORS", "Frame", "Sequence", "SensorProfile", "get_sensor", "make_frame", "open_sequence"]
