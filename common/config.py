"""Typed configuration: frozen dataclasses checked field by field, and ``comply.toml``.

A config class is a frozen dataclass whose fields are ``float``, ``int``, ``bool``, ``str``,
``Path``, ``X | None`` of those, tuples of those, or another config class (a TOML table). Each
field is declared with :func:`setting`, which gives its default and its allowed range; the
class's ``__post_init__`` starts with :func:`check`, which converts and checks every field by its
type and range. Rules between fields follow ``check`` in ``__post_init__``. Every problem raises
:class:`~common.errors.ConfigError` naming the key and what it accepts, e.g.
``controller.kp_force = -1.0: expected a number ≥ 0``; keys read from a file are named with
their table and the file.

``comply.toml`` holds one table per service (:data:`TABLES`); a service reads its own table with
:func:`load_table` and refuses a file with any other top-level key.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from common.errors import ConfigError

C = TypeVar("C")

TABLES = ("robot", "sim", "controller", "predictor", "supervisor", "recorder")
"""The tables of ``comply.toml``: the robot every service serves (``[robot]``, read by the
controller and the predictor), then one per service process."""

_BOUNDS = "bounds"


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The range of a number: ``ge`` ≤ x, ``gt`` < x, x ≤ ``le``, x < ``lt`` (None: open)."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    unit: str = ""

    def admits(self, x: float) -> bool:
        """Whether the finite number ``x`` is within the bounds."""
        return not (
            (self.ge is not None and x < self.ge)
            or (self.gt is not None and x <= self.gt)
            or (self.le is not None and x > self.le)
            or (self.lt is not None and x >= self.lt)
        )

    def text(self) -> str:
        """The bounds in words, e.g. ``in (0, 60] s`` or ``≥ 0`` ("" for none)."""
        lo = (self.ge, "[") if self.ge is not None else (self.gt, "(")
        hi = (self.le, "]") if self.le is not None else (self.lt, ")")
        unit = f" {self.unit}" if self.unit else ""
        if lo[0] is not None and hi[0] is not None:
            return f"in {lo[1]}{lo[0]:g}, {hi[0]:g}{hi[1]}{unit}"
        if lo[0] is not None:
            return f"{'≥' if lo[1] == '[' else '>'} {lo[0]:g}{unit}"
        if hi[0] is not None:
            return f"{'≤' if hi[1] == ']' else '<'} {hi[0]:g}{unit}"
        return ""


def setting(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    unit: str = "",
    doc: str = "",
) -> Any:
    """A config field: its ``default`` and, for numbers (and each number of a tuple), the range
    :func:`check` enforces. Numbers are always finite. ``doc``: the key's one-line help, for a
    class whose command line is built from its fields (:func:`field_doc`). (A nested table is a
    plain ``field(default_factory=...)``.)"""
    bounds = Bounds(ge=ge, gt=gt, le=le, lt=lt, unit=unit)
    return dataclasses.field(default=default, metadata={_BOUNDS: bounds, "doc": doc})


def field_doc(f: dataclasses.Field) -> str:
    """The ``doc`` a :func:`setting` field was declared with ("" if none)."""
    return f.metadata.get("doc", "")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _number(key: str, value: Any, integer: bool, bounds: Bounds) -> float | int:
    ok = not isinstance(value, bool) and isinstance(value, int if integer else int | float)
    if ok and not integer:
        value = float(value)
    if not ok or not math.isfinite(value) or not bounds.admits(value):
        kind = "an integer" if integer else "a finite number"
        what = bounds.text()
        raise ConfigError(f"{key} = {value!r}: expected {kind}" + (f" {what}" if what else ""))
    return value


def _convert(key: str, hint: Any, value: Any, bounds: Bounds) -> Any:
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None:
            return None
        (inner,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return _convert(key, inner, value, bounds)
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        return from_dict(hint, value, prefix=f"{key}.")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} = {value!r}: expected a list")
        (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
        return tuple(_convert(f"{key}[{i}]", item, v, bounds) for i, v in enumerate(value))
    if hint is float or hint is int:
        return _number(key, value, hint is int, bounds)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: expected a string")
        return value
    if hint is Path:
        if not isinstance(value, str | Path) or not str(value):
            raise ConfigError(f"{key} = {value!r}: expected a path")
        return Path(value)
    raise TypeError(f"{key}: unsupported config field type {hint!r}")


def check(config: Any) -> None:
    """Convert and check every field of the frozen dataclass ``config`` in place (ints to floats
    where a float is declared, lists to tuples); ConfigError naming the first wrong field."""
    hints = _hints(type(config))
    for f in dataclasses.fields(config):
        bounds = f.metadata.get(_BOUNDS, Bounds())
        value = getattr(config, f.name)
        converted = _convert(f.name, hints[f.name], value, bounds)
        if converted is not value:
            object.__setattr__(config, f.name, converted)


def from_dict(cls: type[C], data: dict, prefix: str = "") -> C:
    """Build config ``cls`` from a (TOML) dict; unknown keys and wrong values are errors naming
    the key with ``prefix`` (the table it is in, e.g. ``"controller."``)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'the config'}: expected a table, got {data!r}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key {prefix}{unknown[0]}; allowed in {prefix.rstrip('.') or 'the top level'}"
            f": {', '.join(sorted(fields))}"
        )
    kw = {}
    for k, v in data.items():
        if dataclasses.is_dataclass(hints[k]):
            kw[k] = _convert(f"{prefix}{k}", hints[k], v, Bounds())
        else:
            kw[k] = v
    try:
        return cls(**kw)
    except ConfigError as e:
        if prefix and not str(e).startswith(prefix):
            raise ConfigError(f"{prefix}{e}") from None
        raise


def read_tables(path: str | Path) -> dict[str, dict]:
    """The tables of config file ``path`` (``comply.toml``): a dict with some of :data:`TABLES`;
    ConfigError naming the file for a missing file, invalid TOML or another top-level key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a directory, not a config file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None
    for key, value in data.items():
        if key not in TABLES or not isinstance(value, dict):
            raise ConfigError(
                f"{path}: top-level key {key!r} is not allowed; the file holds the tables "
                + ", ".join(f"[{t}]" for t in TABLES)
                + " (each service's keys under its own table)"
            )
    return data


def table_data(path: str | Path | None, table: str) -> dict:
    """The keys of table ``[table]`` of config file ``path`` as a new dict ({} for ``path``
    None or a file without the table); the file is checked by :func:`read_tables`."""
    if table not in TABLES:
        raise ValueError(f"no table {table!r} in the config file")
    return {} if path is None else dict(read_tables(path).get(table, {}))


def load_table(cls: type[C], path: str | Path | None, table: str) -> C:
    """Config ``cls`` from table ``[table]`` of config file ``path`` (its defaults where the file
    has no such table; all defaults for ``path`` None); errors name the file and the key."""
    data = table_data(path, table)
    try:
        return from_dict(cls, data, prefix=f"{table}.")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def with_options(config: C, table: str, source: str = "command line", **options: Any) -> C:
    """``config`` with the command-line ``options`` that were given (None: not given) in place of
    its keys, checked as the file's are; ConfigError ``SOURCE: table.key = ...`` naming the table
    (e.g. ``"supervisor.detector"``) and the key of a value that is not allowed."""
    given = {k: v for k, v in options.items() if v is not None}
    if not given:
        return config
    try:
        return dataclasses.replace(config, **given)
    except ConfigError as e:
        raise ConfigError(f"{source}: {table}.{e}") from None


def to_dict(config: Any) -> dict:
    """A config as plain values (for logs and evaluation files)."""
    return dataclasses.asdict(config)


def to_toml_values(config: Any) -> dict:
    """A config as TOML values: tables for nested configs, paths as strings, unset (None) keys
    left out (TOML has no null)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if value is None:
            continue
        if dataclasses.is_dataclass(value):
            value = to_toml_values(value)
        elif isinstance(value, Path):
            value = str(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def non_default(config: Any) -> dict:
    """The top-level keys of ``config`` whose values differ from its class's defaults, as plain
    values (a nested table counts as one key): what a log line should name."""
    values, defaults = to_dict(config), to_dict(type(config)())
    return {k: v for k, v in values.items() if v != defaults[k]}
