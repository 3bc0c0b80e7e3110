"""The exceptions this library raises for bad input: the public name of `odometry.base.errors`.

They are defined in the base layer, which every package imports, so that readers, the loop closer and the
evaluation raise one hierarchy; catch them here (``from loopclosure.errors import DataError``) or there.
"""

from odometry.base.errors import (
    ConfigError,
    DataError,
    DroppedPointsWarning,
    EmptyScanError,
    FileFormatError,
    LoopClosureError,
    MapFileError,
    NonFiniteError,
    OutputFolderError,
    PoseMismatchError,
    StampError,
    UnknownSchemeError,
    WeightsError,
    WorkerDiedError,
)

__all__ = [
    "ConfigError",
    "DataError",
    "DroppedPointsWarning",
    "EmptyScanError",
    "FileFormatError",
    "LoopClosureError",
    "MapFileError",
    "NonFiniteError",
    "OutputFolderError",
    "PoseMismatchError",
    "StampError",
    "UnknownSchemeError",
    "WeightsError",
    "WorkerDiedError",
]
