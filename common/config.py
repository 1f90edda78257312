"""Typed service configs from TOML: nested frozen dataclasses, checked key by key.

A config class is a frozen dataclass whose fields are ``float``, ``int``, ``bool``, ``str``,
``float | None``, tuples of those, or another config dataclass (a TOML table). Values are checked
by type here and by range in each class's ``__post_init__``; any problem raises
:class:`~common.errors.ConfigError` naming the key (``detector.threshold``) and what is allowed.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from common.errors import ConfigError

C = TypeVar("C")


def _convert(key: str, hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(key, args[0], value)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        return from_dict(hint, value, prefix=f"{key}.")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
        return tuple(_convert(f"{key}[{i}]", item, v) for i, v in enumerate(value))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{key}: unsupported config field type {hint!r}")


def from_dict(cls: type[C], data: dict, prefix: str = "") -> C:
    """Build config ``cls`` from a (TOML) dict; unknown keys and wrong types are errors."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ConfigError(
            f"unknown key {prefix}{unknown[0]}; allowed in {prefix.rstrip('.') or 'the top level'}"
            f": {', '.join(sorted(fields))}"
        )
    kw = {k: _convert(f"{prefix}{k}", hints[k], v) for k, v in data.items()}
    try:
        return cls(**kw)
    except ConfigError as e:
        if prefix and not str(e).startswith(prefix):
            raise ConfigError(f"{prefix}{e}") from None
        raise


def load_toml(cls: type[C], path: str | Path) -> C:
    """Read config ``cls`` from a TOML file; errors name the file and the key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def to_dict(config: Any) -> dict:
    """A config as plain values (for logs and evaluation files)."""
    return dataclasses.asdict(config)


def non_default(config: Any) -> dict:
    """The top-level keys of ``config`` whose values differ from its class's defaults, as plain
    values (a nested table counts as one key): what a log line should name."""
    values, defaults = to_dict(config), to_dict(type(config)())
    return {k: v for k, v in values.items() if v != defaults[k]}
