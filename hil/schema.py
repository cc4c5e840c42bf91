"""Declarative validation of configuration tables (TOML files, ``--set`` options, dicts).

A schema is a dict of :class:`Field` (or nested schema dicts for sub-tables). :func:`validate`
refuses an unknown key, a wrong type or an out-of-range value with a :class:`ConfigError` that
names the field (dotted path), the value and the limit, and returns a new dict with every
default filled in. Nothing is coerced silently except an integer where a float is expected.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError

Schema = Mapping[str, "Field | Schema"]
_REQUIRED = object()


@dataclass(frozen=True)
class Field:
    """One configuration value: its type (``int``, ``float``, ``bool``, ``str``, ``list``),
    default (omit: required), bounds, allowed choices and a one-line description."""

    kind: type
    default: Any = _REQUIRED
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[Any, ...] | None = None
    exclusive_minimum: bool = False
    doc: str = ""

    @property
    def required(self) -> bool:
        return self.default is _REQUIRED

    def check(self, name: str, value: Any) -> Any:
        kind = self.kind
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise fail(name, value, "must be a number")
            value = float(value)
            if not math.isfinite(value):
                raise fail(name, value, "must be finite")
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
        if self.choices is not None and value not in self.choices:
            raise fail(name, value, f"is not one of {list(self.choices)}")
        if self.minimum is not None:
            if self.exclusive_minimum and not value > self.minimum:
                raise fail(name, value, f"must be > {self.minimum}")
            if value < self.minimum:
                raise fail(name, value, f"is below the minimum {self.minimum}")
        if self.maximum is not None and value > self.maximum:
            raise fail(name, value, f"is above the maximum {self.maximum}")
        return value


def fail(name: str, value: object, limit: str) -> ConfigError:
    """The house error message: field, value, limit."""
    return ConfigError(f"config '{name}': value {value!r} {limit}")


def validate(data: Mapping[str, Any] | None, schema: Schema, prefix: str = "") -> dict[str, Any]:
    """Check ``data`` against ``schema``; returns the values with defaults filled in."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise fail(prefix.rstrip(".") or "<root>", data, "must be a table")
    for key in data:
        if key not in schema:
            allowed = ", ".join(sorted(schema))
            raise fail(f"{prefix}{key}", data[key], f"is not a known key (allowed: {allowed})")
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
                lo = "" if spec.minimum is None else spec.minimum
                hi = "" if spec.maximum is None else spec.maximum
                bounds = f" [{lo}..{hi}]"
            if spec.choices is not None:
                bounds = f" {list(spec.choices)}"
            lines.append(f"{name} ({spec.kind.__name__}, default {default}{bounds}): {spec.doc}")
        else:
            lines.extend(describe(spec, name + "."))
    return lines
