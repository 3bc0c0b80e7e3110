"""Which descriptor a SLAM run uses, and the torch threads it may take.

Without a choice a run uses Scan Context: the shipped MinkUNeXt-SI weights come from a short CPU run and
retrieve worse than Scan Context (docs/model_card.md), so MinkUNeXt-SI runs only when asked for by name or
when weights are given.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from loopclosure.descriptor import DEFAULT_WEIGHTS, DESCRIPTORS, Descriptor, load_descriptor
from odometry.base.errors import ConfigError
from odometry.base.sensors import SensorProfile

#: What a run uses when no descriptor is named.
DEFAULT_DESCRIPTOR = "scancontext"


def choose_descriptor(descriptor: str | None, weights: str | os.PathLike[str] | None = None) -> str:
    """What `load_descriptor` loads for a run: a registered name, or the path of ``weights`` (MinkUNeXt-SI).

    Raises `ConfigError` for an unknown name, weights given to Scan Context, a missing weights file, or
    MinkUNeXt-SI asked for without weights when no default weights are installed.
    """
    if descriptor is not None and descriptor not in DESCRIPTORS:
        raise ConfigError(f"unknown descriptor {descriptor!r}; expected one of {', '.join(DESCRIPTORS)}")
    if weights is not None:
        if descriptor == "scancontext":
            raise ConfigError("--weights is for minkunext-si; scancontext has no weights")
        if not Path(weights).is_file():
            raise ConfigError("weights file does not exist", path=weights)
        return str(weights)
    if descriptor == "minkunext-si" and not DEFAULT_WEIGHTS.is_file():
        raise ConfigError(f"no default MinkUNeXt-SI weights at {DEFAULT_WEIGHTS}; pass --weights PATH")
    return descriptor or DEFAULT_DESCRIPTOR


def slam_descriptor(
    descriptor: str | Descriptor | None,
    weights: str | os.PathLike[str] | None,
    sensor: str | SensorProfile | None,
) -> Descriptor:
    """The descriptor of a run: ``descriptor`` itself when it is one, else `choose_descriptor`'s, loaded."""
    if isinstance(descriptor, Descriptor):
        if weights is not None:
            raise ConfigError("weights go with a descriptor name, not with a descriptor object")
        return descriptor
    return load_descriptor(choose_descriptor(descriptor, weights), sensor=sensor)


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` for the block, then restored. Nothing to do when torch was
    never imported (a descriptor without a network) or ``threads`` is None."""
    torch = sys.modules.get("torch")
    if threads is None or torch is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
