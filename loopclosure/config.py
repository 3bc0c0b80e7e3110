"""The base of every typed configuration: pydantic models that load from and dump to YAML."""

from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar, Self

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from loopclosure.errors import ConfigError


class YamlConfig(BaseModel):
    """A strict (unknown keys are errors) pydantic model with YAML input and output.

    Subclasses set `kind` so errors say which config a bad file was read as.
    """

    model_config = ConfigDict(extra="forbid")
    kind: ClassVar[str] = "config"

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> Self:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"cannot read the {cls.kind}: {err}", path=path) from None
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            raise ConfigError(f"invalid {cls.kind}: {err}", path=path) from None

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)
