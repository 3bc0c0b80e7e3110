"""LiDAR loop closure around the MinkUNeXt-SI place descriptor.

Importing the package is cheap: torch, gtsam and small_gicp are imported by the modules that need them.
"""

__version__ = "0.1.0"
