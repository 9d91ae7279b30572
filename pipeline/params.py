"""Frozen parameter dataclasses built from TOML tables, validated when loaded.

A stage declares its parameters as a frozen dataclass whose fields use :func:`param`::

    @dataclass(frozen=True)
    class ServoParams:
        gain_z: float = param(0.5, lo=0.0, hi=10.0, doc="PD gain on e_c (m per unit error)")
        mode: str = param("pd", choices=("pd", "pd_ff"))

and :func:`build` turns a TOML table into an instance.  An unknown key, a wrong type or a value out of
range raises :class:`ConfigError` naming the key, the file and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration value is malformed; the message names the key, the file and the fix."""


def param(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
          choices: tuple | None = None, doc: str = "") -> Any:
    """A dataclass field with validation metadata.

    Parameters
    ----------
    default : the default value; tuples/lists are copied per instance.
    lo, hi : inclusive bounds for numbers (and for every element of a numeric tuple).
    choices : allowed values for strings.
    doc : one line with the unit, shown in error messages.
    """
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple, not a mutable list/dict, as a parameter default")
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type) -> Any:
    """A field holding a nested parameter dataclass, defaulting to its defaults."""
    return dataclasses.field(default_factory=cls)


def load_toml(path: str | Path) -> dict:
    """Read a TOML file; a syntax error becomes a :class:`ConfigError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist; pass an existing .toml file "
                          f"(the defaults are in data/configs/)")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax at that line") from exc


def _range_text(meta: dict) -> str:
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices:
        return "one of " + ", ".join(repr(c) for c in choices)
    if lo is not None and hi is not None:
        return f"in [{lo}, {hi}]"
    if lo is not None:
        return f">= {lo}"
    if hi is not None:
        return f"<= {hi}"
    return "any value"


def _check_number(value: Any, meta: dict, key: str, source: str) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{source}: {key} = {value} is not finite; allowed: {_range_text(meta)}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        doc = f" ({meta['doc']})" if meta.get("doc") else ""
        raise ConfigError(f"{source}: {key} = {value} is out of range{doc}; allowed: {_range_text(meta)}")


def _convert(value: Any, annotation: Any, meta: dict, key: str, source: str) -> Any:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation)]
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, meta, key, source)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[-1])
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: [{key}] must be a table, got {type(value).__name__}")
        return build(annotation, value, source, prefix=key)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: {key} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], meta, f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{source}: {key} must have {len(args)} elements, got {len(value)}")
        return tuple(_convert(v, a, meta, f"{key}[{i}]", source) for i, (a, v) in enumerate(zip(args, value)))
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {key} must be a number, got {value!r}")
        value = float(value)
        _check_number(value, meta, key, source)
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {key} must be an integer, got {value!r}")
        _check_number(value, meta, key, source)
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {key} must be true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {key} must be a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{source}: {key} = {value!r} is not allowed; allowed: {_range_text(meta)}")
        return value
    raise TypeError(f"parameter {key}: unsupported annotation {annotation!r}")


def build(cls: type, table: dict | None, source: str = "<defaults>", prefix: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from a TOML table, validating every key.

    Parameters
    ----------
    cls : a dataclass whose fields carry :func:`param` metadata.
    table : the TOML table (``None`` gives the defaults).
    source : the file the table came from, for error messages.
    prefix : the dotted key of this table inside the file.
    """
    table = dict(table or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        where = f"[{prefix}]" if prefix else "the top level"
        raise ConfigError(f"{source}: unknown key {prefix + '.' if prefix else ''}{unknown[0]} in {where}; "
                          f"known keys: {', '.join(sorted(fields))}")
    values = {}
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        values[name] = _convert(value, hints[name], dict(fields[name].metadata), key, source)
    try:
        instance = cls(**values)
    except TypeError as exc:
        raise ConfigError(f"{source}: [{prefix or 'top level'}] {exc}") from exc
    # Defaults are validated too, so a wrong default is caught by the first test that builds it.
    for name, f in fields.items():
        if name not in values and f.metadata:
            value = getattr(instance, name)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                _check_number(value, dict(f.metadata), f"{prefix + '.' if prefix else ''}{name}", source)
    check = getattr(instance, "validate", None)
    if callable(check):
        try:
            check()
        except ValueError as exc:
            raise ConfigError(f"{source}: [{prefix or 'top level'}] {exc}") from exc
    return instance


def to_dict(instance: Any) -> dict:
    """The TOML-like nested dict of a parameter dataclass (tuples as lists)."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v
    return plain(instance)


def with_command_line(config: Any, section: str, values: dict) -> Any:
    """``config`` (a frozen dataclass of parameter sections) with the command line's ``values`` for its
    ``section`` applied (a value ``None`` was not given), validated as :func:`build` validates a file's."""
    current = getattr(config, section)
    table = {**to_dict(current), **{k: v for k, v in values.items() if v is not None}}
    return dataclasses.replace(config, **{section: build(type(current), table, "the command line", section)})
