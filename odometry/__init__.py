"""Frames, sequences, sequence readers, the LiDAR simulator and the KISS-ICP front end, over the base layer.

``odometry.base`` is the library's base layer (errors, SE(3) and trajectory maths, sensor profiles, file
writing, configs, progress); it imports nothing of the rest, so ``loopclosure`` and ``eval`` build on it.
Importing this package imports nothing else: the names below load their module on first use, so that
``import odometry.base.errors`` (which runs this file) does not pull in the readers.
"""

from importlib import import_module

_EXPORTS = {
    "Frame": "odometry.frame",
    "Sequence": "odometry.frame",
    "make_frame": "odometry.frame",
    "open_sequence": "odometry.datasets",
    "SENSORS": "odometry.base.sensors",
    "SensorProfile": "odometry.base.sensors",
    "get_sensor": "odometry.base.sensors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'odometry' has no attribute {name!r}")
    return getattr(import_module(_EXPORTS[name]), name)
