"""Config files of a dataclass (a training recipe, a run's config.json): strict keys, typed values.

A file is a YAML mapping (JSON is YAML too) of the dataclass's fields; a field that is
itself a dataclass is a nested mapping. A key that is not a field is refused (a typo
never silently falls back to a default), and each value must have its field's type:
true/false for a bool, an integer for an int, a finite number for a float, text for a
str, ``null`` where the field allows None. What the values mean (ranges, combinations)
is checked by whoever uses the config.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from services.common.robot import ConfigError

T = TypeVar("T")


def read_yaml(path: str | Path, missing: str = "file not found") -> Any:
    """What the YAML file ``path`` holds (ConfigError "<path>: <missing>" when there is no such
    file, or naming the YAML error on one line)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: {missing}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: cannot parse YAML: {' '.join(str(exc).split())}") from exc


def read_mapping(path: str | Path) -> dict[str, Any]:
    """The YAML mapping in ``path`` (ConfigError: missing, not YAML, not a mapping)."""
    raw = read_yaml(path, "config file not found")
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of fields, got {type(raw).__name__}")
    return raw


def load(cls: type[T], path: str | Path) -> T:
    """``cls`` from the file ``path`` (fields not in the file keep their defaults)."""
    return from_mapping(cls, read_mapping(path), str(path))


def from_mapping(cls: type[T], raw: dict[str, Any], source: str = "<dict>", prefix: str = "") -> T:
    """``cls(**raw)`` with every key known and every value of its field's type (ConfigError)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(prefix + k for k in unknown)} "
                          f"(not fields of {cls.__name__})")
    values = {}
    for name, value in raw.items():
        hint, key = hints[name], prefix + name
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {key} must be a mapping of {hint.__name__} fields, got {value!r}")
            values[name] = from_mapping(hint, value, source, key + ".")
        else:
            values[name] = _typed(hint, value, source, key)
    return cls(**values)


def _typed(hint: Any, value: Any, source: str, key: str) -> Any:
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union \
        else (hint,)
    if value is None and type(None) in options:
        return None
    for kind in options:
        if kind is bool and isinstance(value, bool):
            return value
        if kind is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        if kind is str and isinstance(value, str):
            return value
    wanted = {bool: "true or false", int: "an integer", float: "a finite number", str: "text", type(None): "null"}
    raise ConfigError(f"{source}: {key} must be {' or '.join(wanted.get(k, str(k)) for k in options)}, got {value!r}")
