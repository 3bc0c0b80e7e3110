"""The base of every typed configuration: strict pydantic models that load from and dump to YAML.

Every stage's config (front end, descriptor, detector, verifier, pose graph, outputs, training) is a
`YamlConfig`; a config that holds others embeds them as fields, so one YAML file nests them by section.
``to_yaml`` writes each option under a comment with its description, and ``from_yaml`` reads that file
back (or one of its sections).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Hashable
from pathlib import Path
from typing import ClassVar, Self

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from odometry.base.errors import ConfigError, LoopClosureError
from odometry.base.files import read_text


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
    def from_yaml(cls, path: str | os.PathLike[str], section: str | None = None) -> Self:
        """The config in a YAML file; ``section`` reads one top-level key of it instead (e.g. ``"loop_closer"``
        of the file ``loopclosure dump-config`` writes)."""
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
        if section is not None:
            if not isinstance(data, dict) or section not in data:
                raise ConfigError(f"the file has no {section!r} section for the {cls.kind}", path=path)
            data = data[section] or {}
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
        """Every option with its value, each under a comment saying what it does; `from_yaml` reads it back."""
        return "\n".join(_commented_yaml(self)) + "\n"


def _commented_yaml(model: BaseModel, depth: int = 0) -> list[str]:
    pad = "  " * depth
    values = model.model_dump(mode="json")
    lines = []
    for name, info in type(model).model_fields.items():
        if info.description:
            lines.append(f"{pad}# {info.description}")
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            lines.append(f"{pad}{name}:")
            lines.extend(_commented_yaml(value, depth + 1))
        elif dataclasses.is_dataclass(value):  # a stage's own dataclass config, embedded (see its docstring)
            lines.append(f"{pad}{name}:")
            lines.extend(f"{pad}  {key}: {_flow(item)}" for key, item in values[name].items())
        else:
            lines.append(f"{pad}{name}: {_flow(values[name])}")
    return lines


def _flow(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=1000).strip().removesuffix("...").strip()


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
