"""The base of every typed configuration: pydantic models that load from and dump to YAML."""

from __future__ import annotations

import math
import os
from collections.abc import Hashable
from pathlib import Path
from typing import ClassVar, Self

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from loopclosure.errors import ConfigError, LoopClosureError
from loopclosure.files import read_text


class YamlConfig(BaseModel):
    """A strict (unknown keys are errors) pydantic model with YAML input and output.

    Every number of a config file must be finite: NaN or infinity (``.nan``, ``.inf``, ``"nan"``) is an error
    naming its key, as no option means anything by them, and a key given twice in one mapping is an error (YAML
    would keep the last silently). An empty file is the defaults. Subclasses set `kind` so errors say which
    config a bad file was read as.
    """

    model_config = ConfigDict(extra="forbid")
    kind: ClassVar[str] = "config"

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> Self:
        path = Path(path)
        if path.is_dir():
            raise ConfigError(f"the {cls.kind} is a folder, not a YAML file", path=path)
        try:
            text = read_text(path, cls.kind)
        except LoopClosureError as err:
            raise ConfigError(err.reason, path=path) from None
        try:
            data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
        except yaml.YAMLError as err:
            raise ConfigError(f"the {cls.kind} is not valid YAML: {err}", path=path) from None
        except RecursionError:
            raise ConfigError(f"the {cls.kind} nests too deeply to be a config", path=path) from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(
                f"the {cls.kind} must be a mapping of option: value, found a {type(data).__name__}", path=path
            )
        try:
            config = cls.model_validate(data)
        except ValidationError as err:
            raise ConfigError(f"invalid {cls.kind}: {err}", path=path) from None
        bad = next(_nonfinite_numbers(config.model_dump()), None)
        if bad is not None:
            raise ConfigError(f"invalid {cls.kind}: {bad[0]} is {bad[1]}, expected a finite number", path=path)
        return config

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a mapping that gives one key twice."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, Hashable):
                continue  # the base class reports an unhashable key
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"key {key!r} is given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _nonfinite_numbers(value, key: str = ""):
    """(dotted key, value) of every NaN or infinite float in a dumped config."""
    if isinstance(value, float) and not math.isfinite(value):
        yield key, value
    elif isinstance(value, dict):
        for name, item in value.items():
            yield from _nonfinite_numbers(item, f"{key}.{name}" if key else str(name))
    elif isinstance(value, list | tuple):
        for position, item in enumerate(value):
            yield from _nonfinite_numbers(item, f"{key}[{position}]")
