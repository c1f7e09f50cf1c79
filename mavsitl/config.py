"""TOML → frozen dataclasses, with errors that name the file, the field and what was expected.

Every configuration section in mavsitl (airframes, sensors, run options) is a frozen dataclass whose
fields carry ``metadata={"unit": ..., "doc": ...}`` and optionally a ``"check"`` (a predicate with a
description). :func:`build` turns a TOML table into such a dataclass and rejects unknown keys, missing
required keys, wrong types and values that fail their check, always with one sentence that a user can
act on::

    pelican.toml: field 'motor.resistance_ohm': expected a number > 0, got -1.0

Field names carry their unit as a suffix (``mass_kg``, ``rate_hz``); the unit is also recorded in the
metadata so a meta-test can check that every field has one.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration file or table is invalid; the message names the file and the field."""


@dataclasses.dataclass(frozen=True, slots=True)
class Check:
    """A value constraint with a human description used in error messages."""

    predicate: Callable[[Any], bool]
    expected: str
    choices: tuple[str, ...] = ()  # one_of's, for a "did you mean" on a wrong case


def positive() -> Check:
    return Check(lambda v: v > 0 and math.isfinite(v), "a finite number > 0")


def non_negative() -> Check:
    return Check(lambda v: v >= 0 and math.isfinite(v), "a finite number >= 0")


def finite() -> Check:
    return Check(lambda v: math.isfinite(v), "a finite number")


def in_range(lo: float, hi: float) -> Check:
    return Check(lambda v: lo <= v <= hi, f"a number in [{lo}, {hi}]")


def one_of(*choices: str) -> Check:
    return Check(lambda v: v in choices, "one of " + ", ".join(repr(c) for c in choices), choices)


def all_finite() -> Check:
    return Check(lambda v: all(math.isfinite(x) for x in _flatten(v)), "finite numbers")


def all_non_negative() -> Check:
    return Check(lambda v: all(math.isfinite(x) and x >= 0 for x in _flatten(v)), "finite numbers >= 0")


def param(default: Any = dataclasses.MISSING, *, unit: str, doc: str, check: Check | None = None) -> Any:
    """A dataclass field with its unit, a one-line description and an optional check."""
    meta = {"unit": unit, "doc": doc}
    if check is not None:
        meta["check"] = check
    if isinstance(default, list | dict):
        raise TypeError("use tuples, not mutable defaults")
    return dataclasses.field(default=default, metadata=meta)


def _flatten(v: Any) -> list[float]:
    if isinstance(v, tuple | list):
        out: list[float] = []
        for x in v:
            out.extend(_flatten(x))
        return out
    return [v]


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {len(args)} numbers"
    if dataclasses.is_dataclass(tp):
        return "a table"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp) if a is not type(None))
    return str(tp)


def _convert(value: Any, tp: Any, where: str, file: str) -> Any:
    """Convert a TOML value to the annotated type, or raise ConfigError naming the field."""
    origin = typing.get_origin(tp)
    fail = ConfigError(f"{file}: field '{where}': expected {_type_name(tp)}, got {value!r}")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        deeper: list[ConfigError] = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where, file)
            except ConfigError as exc:
                # An error inside the value (a field of a table, an element of a list) says more than
                # "expected a table or ...": the value had the alternative's shape, one part was wrong.
                if not str(exc).startswith(f"{file}: field '{where}': expected"):
                    deeper.append(exc)
        if deeper:
            raise deeper[0]
        raise fail
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise fail
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise fail
        return value
    if tp is str:
        if not isinstance(value, str):
            raise fail
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise fail
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]", file) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(
                f"{file}: field '{where}': expected a list of {len(args)} values, got {len(value)}"
            )
        return tuple(_convert(v, a, f"{where}[{i}]", file)
                     for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise fail
        return build(tp, value, file=file, prefix=where)
    raise TypeError(f"unsupported config type {tp!r} at {where}")


def build(cls: type, table: Mapping[str, Any], *, file: str = "<config>", prefix: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from a TOML table, validating every field."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise ConfigError(
            f"{file}: field '{where}': unknown key (expected one of: {', '.join(sorted(fields))})"
        )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        where = f"{prefix}.{name}" if prefix else name
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                unit = f.metadata.get("unit", "")
                unit_txt = f" in {unit}" if unit and unit != "1" else ""
                raise ConfigError(
                    f"{file}: field '{where}': missing (expected {_type_name(hints[name])}{unit_txt}: "
                    f"{f.metadata.get('doc', '')})"
                )
            continue
        value = _convert(table[name], hints[name], where, file)
        check: Check | None = f.metadata.get("check")
        if check is not None and value is not None:
            try:
                ok = check.predicate(value)
            except TypeError:
                ok = False
            if not ok:
                hint = next((f" (did you mean {c!r}?)" for c in check.choices
                             if isinstance(value, str) and c.lower() == value.strip().lower()), "")
                raise ConfigError(f"{file}: field '{where}': expected {check.expected}, got {table[name]!r}"
                                  + hint)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:
        # __post_init__ cross-field checks raise ValueError("field 'x': ..."), prefixed here with the file.
        raise ConfigError(f"{file}: {exc}") from None


# The seed range every command accepts: numpy takes any integer >= 0, but a run's seed is also written
# into its log, its report and the Zenoh info as a 64-bit integer.
SEED_MAX = 2**63 - 1


# Pacing factors the clock can hold (``--speed``, a scenario's ``speed``): below this a 4 ms block waits
# for hours (and a sleep overflows the platform's time_t long before 1e-300); above it 'max' is meant.
SPEED_MIN, SPEED_MAX = 1e-3, 1e6


def check_seed(value: Any, where: str) -> int:
    """``value`` as a seed, or ConfigError naming ``where`` (an option or a file's field)."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= SEED_MAX:
        raise ConfigError(f"{where}: expected an integer from 0 to 2**63 - 1, got {value!r}")
    return value


def file_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be read as an input file (missing, a directory, a device or a pipe, not
    readable), or None. Checked up front so that a user's mistake is one line naming the file, not an
    OSError from deep inside a loader (or a read that never ends, from /dev/zero or a FIFO)."""
    if str(path) == "":
        return "expected a file name, got ''"
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        return "file not found"
    except OSError as exc:
        return f"cannot read it: {exc.strerror or exc}"
    if stat.S_ISDIR(st.st_mode):
        return "is a directory, expected a file"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file"
    if not os.access(p, os.R_OK):
        return "cannot read it: permission denied"
    return None


def read_text(path: str | Path) -> str:
    """A UTF-8 text file's content; ConfigError naming the file if it cannot be read or decoded."""
    p = Path(path)
    problem = file_problem(path)
    if problem is not None:
        raise ConfigError(problem if str(path) == "" else f"{p}: {problem}")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read it: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a UTF-8 text file (byte 0x{data[exc.start]:02x} at offset "
                          f"{exc.start})") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning syntax errors and unreadable, missing or binary files into ConfigError."""
    text = read_text(path)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{Path(path)}: invalid TOML: {exc}") from None


def to_dict(obj: Any) -> Any:
    """A dataclass as plain JSON-able data (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    return obj
