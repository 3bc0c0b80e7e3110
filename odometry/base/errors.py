"""The exceptions this library raises for bad input.

Part of the base layer, shared by every other (`odometry`, `loopclosure`, `eval`), so that a user catches one
hierarchy whatever part of the library the error comes from; `loopclosure.errors` is the public name of the
same classes. Every error names the file (and the frame, where there is one) and says what is wrong with it.
"""

from __future__ import annotations

from os import PathLike


class LoopClosureError(Exception):
    """Base class of every error raised by this library for bad input or configuration, or for a run that
    cannot go on (its outputs folder, a worker process)."""

    def __init__(self, message: str, *, path: str | PathLike[str] | None = None, frame: int | None = None):
        self.path = None if path is None else str(path)
        self.frame = frame
        where = []
        if self.path is not None:
            where.append(self.path)
        if frame is not None:
            where.append(f"frame {frame}")
        self.reason = message
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


class DataError(LoopClosureError, ValueError):
    """A data file is missing, truncated, malformed or holds values that cannot be used."""


class FileFormatError(DataError):
    """A file does not have the layout its format requires (size, header, field types, columns)."""


class EmptyScanError(DataError):
    """A scan has no usable point (empty file, or nothing left after filtering)."""


class NonFiniteError(DataError):
    """A scan holds NaN or infinite coordinates and the policy says to reject them."""


class PoseMismatchError(DataError):
    """Poses and scans (or two trajectories) do not correspond: different counts or stamps."""


class StampError(DataError):
    """Frame stamps are not finite or do not strictly increase (equal, decreasing)."""


class UnknownSchemeError(LoopClosureError, ValueError):
    """A sequence URI names a scheme that no reader is registered for."""


class ConfigError(LoopClosureError, ValueError):
    """A configuration value or file is invalid."""


class WeightsError(LoopClosureError, ValueError):
    """A weights file is missing, corrupted, or built for another architecture or sensor."""


class MapFileError(DataError):
    """A saved map file is corrupted, truncated or of an incompatible version."""


class OutputFolderError(LoopClosureError, OSError):
    """A run's outputs folder cannot take its outputs: not a folder, not writable, too little room, or holding
    the outputs of an earlier run (checked before the first frame), or a write failed during the run."""


class WorkerDiedError(LoopClosureError, RuntimeError):
    """A worker process of a run (the odometry process, a read-ahead worker) ended without a result: killed,
    out of memory, or crashed."""


class DroppedPointsWarning(UserWarning):
    """Points of a scan that cannot be real returns (NaN, infinite, absurdly far) were dropped; the message
    names the scan and counts them."""
