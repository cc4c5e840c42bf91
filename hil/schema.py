"""Declarative validation of configuration tables (TOML files, ``--set`` options, dicts).

A schema is a dict of :class:`Field` (or nested schema dicts for sub-tables). :func:`validate`
refuses an unknown key, a wrong type or an out-of-range value with a :class:`ConfigError` that
names the field (dotted path), the value and the limit, and returns a new dict with every
default filled in. Nothing is coerced silently except an integer where a float is expected.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError

Schema = Mapping[str, "Field | Schema"]
Fail = Callable[[str, object, str], Exception]
"""``fail(field, value, limit)`` -> the exception to raise (:func:`fail` by default)."""
_REQUIRED = object()

# Bounds of a run, shared by the run configuration (hil.runs.run_config) and the emulator's fault
# plan (plant_emulator.faults): here, so the emulator need not import the runner's config.
MAX_DURATION_S = 86_400.0
"""Longest run, s (a day: a rig is held for hours)."""
MAX_RUN_CYCLES = 864_000_000
"""Most control cycles of one run (``MAX_DURATION_S`` at the profiles' highest rate, 10 kHz),
the bound of every cycle number in a run configuration. Not a memory bound: the desired
trajectory is evaluated in bounded blocks (:mod:`hil.node.joint_window`), the run log is decimated
beyond ``LoopConfig.log_max_rows`` and every detail log is bounded, so a run's memory does not
grow with its length (README "Long runs")."""


def as_number(value: object) -> float | None:
    """``value`` as a finite float, or None (a bool, a non-number, NaN, inf, an int too
    large for a float: none is a usable configuration number)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def format_number(x: float) -> str:
    """A limit as the docs print it: ``1000000`` -> ``1e6``, ``0.5`` -> ``0.5``, ``math.pi``
    -> ``pi`` (exact: a number that the short form would round is printed in full)."""
    if abs(x) == math.pi:
        return "-pi" if x < 0 else "pi"
    if float(x).is_integer() and abs(x) < 1e5:
        return str(int(x))
    text = f"{x:.6g}"
    if float(text) != x:
        return str(x)
    mantissa, sep, exponent = text.partition("e")
    if not sep:
        return text
    return f"{mantissa}e{int(exponent)}"


def range_text(
    minimum: float | None,
    maximum: float | None,
    *,
    exclusive_minimum: bool = False,
    exclusive_maximum: bool = False,
) -> str:
    """The range as an interval, e.g. ``(0, 1]``, ``[1, 1e6]``, ``>= 0`` (one bound)."""
    if minimum is None and maximum is None:
        return "-"
    if maximum is None:
        return f"{'>' if exclusive_minimum else '>='} {format_number(minimum)}"  # type: ignore[arg-type]
    if minimum is None:
        return f"{'<' if exclusive_maximum else '<='} {format_number(maximum)}"
    lo = "(" if exclusive_minimum else "["
    hi = ")" if exclusive_maximum else "]"
    return f"{lo}{format_number(minimum)}, {format_number(maximum)}{hi}"


@dataclass(frozen=True)
class Field:
    """One configuration value: its type (``int``, ``float``, ``bool``, ``str``, ``list``),
    default (omit: required), bounds, allowed choices and a one-line description.

    ``maxlen`` bounds the length of a list. Every number of a configuration file has both
    bounds: a plausible range, documented in the README's schema tables."""

    kind: type
    default: Any = _REQUIRED
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[Any, ...] | None = None
    exclusive_minimum: bool = False
    doc: str = ""
    exclusive_maximum: bool = False
    maxlen: int | None = None

    @property
    def required(self) -> bool:
        return self.default is _REQUIRED

    @property
    def range(self) -> str:
        """The documented range (:func:`range_text`)."""
        return range_text(
            self.minimum,
            self.maximum,
            exclusive_minimum=self.exclusive_minimum,
            exclusive_maximum=self.exclusive_maximum,
        )

    def check(self, name: str, value: Any, fail: Fail | None = None) -> Any:
        """``value`` checked (type, choices, bounds) and normalized; ``fail`` builds the
        refusal (default: this module's :func:`fail`)."""
        fail = _fail_default if fail is None else fail
        kind = self.kind
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise fail(name, value, "must be a number")
            number = as_number(value)
            if number is None:
                raise fail(name, value, "must be finite")
            value = number
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise fail(name, value, "must be an integer")
        elif kind is bool:
            if not isinstance(value, bool):
                raise fail(name, value, "must be true or false")
        elif kind is str:
            if not isinstance(value, str):
                raise fail(name, value, "must be a string")
        elif kind is list:
            if not isinstance(value, list | tuple):
                raise fail(name, value, "must be a list")
            value = list(value)
            if self.maxlen is not None and len(value) > self.maxlen:
                raise fail(name, f"<{len(value)} entries>", f"has more than {self.maxlen}")
            return value
        if self.choices is not None and value not in self.choices:
            raise fail(name, value, f"is not one of {list(self.choices)}")
        if kind is int or kind is float:
            check_range(
                name,
                value,
                self.minimum,
                self.maximum,
                exclusive_minimum=self.exclusive_minimum,
                exclusive_maximum=self.exclusive_maximum,
                fail=fail,
            )
        return value


def check_range(
    name: str,
    value: float,
    minimum: float | None,
    maximum: float | None,
    *,
    exclusive_minimum: bool = False,
    exclusive_maximum: bool = False,
    fail: Fail | None = None,
) -> None:
    """Refuse ``value`` outside ``minimum .. maximum`` (the message names the limit)."""
    fail = _fail_default if fail is None else fail
    if minimum is not None:
        if exclusive_minimum and not value > minimum:
            raise fail(name, value, f"must be > {format_number(minimum)}")
        if value < minimum:
            raise fail(name, value, f"is below the minimum {format_number(minimum)}")
    if maximum is not None:
        if exclusive_maximum and not value < maximum:
            raise fail(name, value, f"must be < {format_number(maximum)}")
        if value > maximum:
            raise fail(name, value, f"is above the maximum {format_number(maximum)}")


def show(value: object, limit: int = 60) -> str:
    """``repr(value)`` for a message, cut to ``limit`` characters (a 400-digit integer or a
    6 x 3 array stays readable on one line)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-2:]}"


def fail(name: str, value: object, limit: str) -> ConfigError:
    """The house error message: field, value, limit."""
    return ConfigError(f"config '{name}': value {show(value)} {limit}")


_fail_default = fail


def refuse_unknown_keys(
    data: Mapping[str, Any], schema: Mapping[str, Any], prefix: str, fail: Fail | None = None
) -> None:
    """A key of ``data`` that ``schema`` does not have is refused, naming the allowed ones."""
    fail = _fail_default if fail is None else fail
    for key in data:
        if key not in schema:
            allowed = ", ".join(sorted(schema))
            raise fail(f"{prefix}{key}", data[key], f"is not a known key (allowed: {allowed})")


def walk_tables(
    data: Mapping[str, Any],
    schema: Mapping[str, Any],
    prefix: str,
    *,
    leaf: Callable[[str, Any, Any], None],
    fail: Fail,
    missing: Callable[[str], Exception],
    optional: Collection[str] = (),
) -> None:
    """The walk of a nested table against a nested schema of *kinds* (the platform file's and
    the profiles' schemas, whose leaves are types or shapes rather than :class:`Field` s):
    unknown keys refused, a missing key refused with ``missing(field)`` unless its dotted name
    is in ``optional``, a sub-table that is not a table refused, and every leaf value handed
    to ``leaf(field, kind, value)``, which owns the type checks and their messages."""
    refuse_unknown_keys(data, schema, prefix, fail)
    for key, kind in schema.items():
        field = f"{prefix}{key}"
        if key not in data:
            if field in optional:
                continue
            raise missing(field)
        value = data[key]
        if isinstance(kind, dict):
            if not isinstance(value, dict):
                raise fail(field, value, "must be a table")
            walk_tables(
                value, kind, field + ".", leaf=leaf, fail=fail, missing=missing, optional=optional
            )
        else:
            leaf(field, kind, value)


def validate(data: Mapping[str, Any] | None, schema: Schema, prefix: str = "") -> dict[str, Any]:
    """Check ``data`` against ``schema``; returns the values with defaults filled in."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise fail(prefix.rstrip(".") or "<root>", data, "must be a table")
    refuse_unknown_keys(data, schema, prefix)
    out: dict[str, Any] = {}
    for key, spec in schema.items():
        name = f"{prefix}{key}"
        if isinstance(spec, Field):
            if key in data:
                out[key] = spec.check(name, data[key])
            elif spec.required:
                raise ConfigError(f"config '{name}': missing (required)")
            else:
                out[key] = spec.default
        else:
            out[key] = validate(data.get(key), spec, name + ".")
    return out


def parse_value(text: str) -> Any:
    """A ``--set KEY=VALUE`` value: TOML literal syntax (``3``, ``2.5``, ``true``, ``"x"``,
    ``[1, 2]``), else the plain string."""
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def describe(schema: Schema, prefix: str = "") -> list[str]:
    """One line per field (``name  type  default  range  doc``), for docs and ``--help``."""
    lines: list[str] = []
    for key, spec in schema.items():
        name = f"{prefix}{key}"
        if isinstance(spec, Field):
            default = "required" if spec.required else repr(spec.default)
            bounds = ""
            if spec.minimum is not None or spec.maximum is not None:
                bounds = f" {spec.range}"
            if spec.choices is not None:
                bounds = f" {list(spec.choices)}"
            lines.append(f"{name} ({spec.kind.__name__}, default {default}{bounds}): {spec.doc}")
        else:
            lines.extend(describe(spec, name + "."))
    return lines
