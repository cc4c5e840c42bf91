"""Bus profiles: bit rates, control rate and the frames of one control cycle (TOML files).

A profile names messages of the DBC, it never repeats their ids or lengths. Shipped profiles
live in ``hil/data/profiles/<name>.toml``; :func:`load_profile` takes such a name or a path and
refuses an unknown key, a wrong type or an out-of-range value, naming the field, the value and
the limit (every number has a plausible range, :data:`RANGES`; the README's profile table).
A control rate given on the command line (``--rate-hz``, :meth:`Profile.replace`) is checked
against the same range.

Schema (version 1)::

    schema_version = 1
    name = "classical-1M"
    description = "..."
    [bus]
    fd = false                  # true: CAN FD bus (FD and classical frames allowed)
    bitrate_bit_s = 1000000     # nominal (arbitration) bit rate
    data_bitrate_bit_s = 5000000  # FD data phase bit rate; only with fd = true
    [cycle]
    rate_hz = 250.0             # control rate: one SYNC and the messages below per cycle
    messages = ["SYNC", "FEEDBACK_{leg}", ...]   # {leg} expands to every leg of the DBC
    [heartbeat]
    message = "HEARTBEAT_{leg}"
    rate_hz = 10.0              # per drive
    staggered = true            # spread over the cycles (hil.protocol.schedule)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.config_file import read_toml
from hil.errors import ConfigError
from hil.schema import Field, as_number, show, walk_tables

SCHEMA_VERSION = 1
MIN_NOMINAL_BITRATE_BIT_S = 10_000.0  # the slowest rate CAN controllers commonly support
MAX_NOMINAL_BITRATE_BIT_S = 1_000_000.0  # ISO 11898: classical CAN and FD arbitration phase
MAX_DATA_BITRATE_BIT_S = 16_000_000.0  # far beyond today's FD transceivers (5-8 Mbit/s)
MIN_RATE_HZ = 5.0
"""Slowest control rate: below it the plant's integration of one period (and the brakes' hold)
is no longer accurate enough for a 1 t platform (at 1-2 Hz the solves become singular)."""
MAX_RATE_HZ = 10_000.0
"""Fastest control rate (the bus budget limits the shipped profiles to about 1.1 kHz)."""
MAX_MESSAGES = 64
"""Most entries of ``cycle.messages`` (the shipped profiles have 3 or 4 patterns)."""

RANGES: dict[str, Field] = {
    "bus.bitrate_bit_s": Field(
        float, minimum=MIN_NOMINAL_BITRATE_BIT_S, maximum=MAX_NOMINAL_BITRATE_BIT_S
    ),
    "bus.data_bitrate_bit_s": Field(
        float,
        minimum=MIN_NOMINAL_BITRATE_BIT_S,
        maximum=MAX_DATA_BITRATE_BIT_S,
        doc=">= bus.bitrate_bit_s",
    ),
    "cycle.rate_hz": Field(float, minimum=MIN_RATE_HZ, maximum=MAX_RATE_HZ),
    "heartbeat.rate_hz": Field(float, minimum=0.1, maximum=1000.0),
}
"""The plausible range of every number of a profile (README, "Bus profiles")."""

_SCHEMA: dict[str, Any] = {
    "schema_version": int,
    "name": str,
    "description": str,
    "bus": {"fd": bool, "bitrate_bit_s": float, "data_bitrate_bit_s": float},
    "cycle": {"rate_hz": float, "messages": list},
    "heartbeat": {"message": str, "rate_hz": float, "staggered": bool},
}
_OPTIONAL = {"description", "bus.data_bitrate_bit_s"}


@dataclass(frozen=True)
class Profile:
    """A validated bus profile. ``data_bitrate_bit_s`` equals the nominal rate when not FD."""

    name: str
    description: str
    fd: bool
    bitrate_bit_s: float
    data_bitrate_bit_s: float
    rate_hz: float
    messages: tuple[str, ...]
    heartbeat_message: str
    heartbeat_rate_hz: float
    heartbeat_staggered: bool
    source: str = "<memory>"

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def replace(
        self,
        *,
        rate_hz: float | None = None,
        bitrate_bit_s: float | None = None,
        data_bitrate_bit_s: float | None = None,
    ) -> Profile:
        """A copy with overridden rates, validated like a file (``None`` keeps a value)."""
        changes: dict[str, Any] = {}
        if rate_hz is not None:
            changes["rate_hz"] = _number("cycle.rate_hz", rate_hz)
        if bitrate_bit_s is not None:
            changes["bitrate_bit_s"] = _number("bus.bitrate_bit_s", bitrate_bit_s)
            if not self.fd and data_bitrate_bit_s is None:
                changes["data_bitrate_bit_s"] = changes["bitrate_bit_s"]
        if data_bitrate_bit_s is not None:
            if not self.fd:
                raise _fail(
                    "bus.data_bitrate_bit_s",
                    data_bitrate_bit_s,
                    "is only allowed with bus.fd = true",
                )
            changes["data_bitrate_bit_s"] = _number("bus.data_bitrate_bit_s", data_bitrate_bit_s)
        profile = dataclasses.replace(self, **changes)
        _check_bitrates(profile.fd, profile.bitrate_bit_s, profile.data_bitrate_bit_s)
        return profile


def _fail(field: str, value: object, limit: str) -> ConfigError:
    return ConfigError(f"profile field '{field}': value {show(value)} {limit}")


def _number(field: str, value: object) -> float:
    """A finite number inside ``RANGES[field]`` (refused naming field, value and limit)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(field, value, "must be a number")
    if as_number(value) is None:
        raise _fail(field, value, "must be finite")
    return float(RANGES[field].check(field, value, _fail))


def _check_bitrates(fd: bool, bitrate: float, data_bitrate: float) -> None:
    if bitrate > MAX_NOMINAL_BITRATE_BIT_S:
        raise _fail(
            "bus.bitrate_bit_s", bitrate, f"is above the CAN limit {MAX_NOMINAL_BITRATE_BIT_S:.0f}"
        )
    _number("bus.bitrate_bit_s", bitrate)
    if fd:
        if data_bitrate < bitrate:
            raise _fail(
                "bus.data_bitrate_bit_s",
                data_bitrate,
                f"must be >= bus.bitrate_bit_s: got {data_bitrate:.0f} < {bitrate:.0f}",
            )
        _number("bus.data_bitrate_bit_s", data_bitrate)


def _check_value(field: str, kind: Any, value: Any) -> None:
    """One value of a profile against its type."""
    if kind is float:
        _number(field, value)
    elif kind is bool or kind is str or kind is int:
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise _fail(field, value, f"must be of type {kind.__name__}")
    elif kind is list and (
        not isinstance(value, list)
        or not value
        or len(value) > MAX_MESSAGES
        or not all(isinstance(v, str) for v in value)
    ):
        raise _fail(
            field, value, f"must be a non-empty list of at most {MAX_MESSAGES} message names"
        )


def _missing(field: str) -> ConfigError:
    return ConfigError(f"profile field '{field}': missing (required)")


def profile_from_dict(data: dict[str, Any], source: str = "<memory>") -> Profile:
    """Validate a parsed profile table and build :class:`Profile`."""
    walk_tables(
        data, _SCHEMA, "", leaf=_check_value, fail=_fail, missing=_missing, optional=_OPTIONAL
    )
    if data["schema_version"] != SCHEMA_VERSION:
        raise _fail("schema_version", data["schema_version"], f"must be {SCHEMA_VERSION}")
    bus = data["bus"]
    fd = bus["fd"]
    bitrate = float(bus["bitrate_bit_s"])
    if "data_bitrate_bit_s" in bus and not fd:
        raise _fail(
            "bus.data_bitrate_bit_s",
            bus["data_bitrate_bit_s"],
            "is only allowed with bus.fd = true",
        )
    if fd and "data_bitrate_bit_s" not in bus:
        raise ConfigError("profile field 'bus.data_bitrate_bit_s': missing (required with fd)")
    data_bitrate = float(bus.get("data_bitrate_bit_s", bitrate))
    _check_bitrates(fd, bitrate, data_bitrate)
    messages = tuple(data["cycle"]["messages"])
    if len(set(messages)) != len(messages):
        raise _fail("cycle.messages", list(messages), "names a message twice")
    heartbeat = data["heartbeat"]
    return Profile(
        name=data["name"],
        description=data.get("description", ""),
        fd=fd,
        bitrate_bit_s=bitrate,
        data_bitrate_bit_s=data_bitrate,
        rate_hz=float(data["cycle"]["rate_hz"]),
        messages=messages,
        heartbeat_message=heartbeat["message"],
        heartbeat_rate_hz=float(heartbeat["rate_hz"]),
        heartbeat_staggered=heartbeat["staggered"],
        source=source,
    )


def _profiles_dir() -> Path:
    # Relative to this file, not importlib.resources: a stale editable install can present
    # ``hil`` as a namespace package, whose resources cannot be listed.
    return Path(__file__).resolve().parents[1] / "data" / "profiles"


def shipped_profile_names() -> tuple[str, ...]:
    """Names of the profiles in ``hil/data/profiles``, sorted."""
    return tuple(sorted(p.stem for p in _profiles_dir().glob("*.toml")))


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a shipped profile by name (``"fd-1M-5M"``) or any profile file by path."""
    text_name = str(name_or_path)
    if isinstance(name_or_path, Path) or text_name.endswith(".toml") or "/" in text_name:
        path = Path(name_or_path)
    else:
        path = _profiles_dir() / f"{text_name}.toml"
        if not path.is_file():
            known = ", ".join(shipped_profile_names())
            raise ConfigError(f"profile {text_name!r}: no such shipped profile (known: {known})")
    data = read_toml(path, "profile file")
    try:
        return profile_from_dict(data, source=str(path))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
