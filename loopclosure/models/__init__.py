"""Place-recognition networks (MinkUNeXt) and their checkpoint format."""

from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig

__all__ = ["MinkUNeXt", "MinkUNeXtConfig"]
