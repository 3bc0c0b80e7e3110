"""Sensor profiles live in `loopclosure.sensors` (the descriptor needs them without importing odometry)."""

from loopclosure.sensors import SENSOR_ALIASES, SENSORS, SensorProfile, get_sensor

__all__ = ["SENSORS", "SENSOR_ALIASES", "SensorProfile", "get_sensor"]
