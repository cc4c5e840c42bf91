"""A fault plan's configuration: the schema of ``[faults]`` and of each ``[[faults.fault]]``
kind (:data:`PLAN_SCHEMA`, :data:`KIND_SCHEMAS`, validated with :mod:`hil.schema`: field,
value and limit named in every refusal) and :func:`fault_from_config`, one table to one fault
(the messages of a bus fault expanded against the DBC, and checked against its direction)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hil.errors import ConfigError, EncodeError
from hil.platform.params import MAX_SEED
from hil.platform.params import RANGES as PARAM_RANGES
from hil.protocol.codec import Protocol
from hil.protocol.profiles import MAX_MESSAGES
from hil.schema import MAX_RUN_CYCLES, Field, fail, validate
from plant_emulator.fault_kinds import (
    BUS_KINDS,
    DIRECTIONS,
    DRIVE_FAULT_CODES,
    EMULATOR_SENDER_PREFIX,
    KINDS,
    BusFault,
    DriveFault,
    Fault,
    Kill,
    PayloadChange,
    SensorNoise,
    SensorStuck,
)

MAX_FAULTS = 1000
"""Most entries of ``[[faults.fault]]`` in one plan."""
MAX_DELAY_PERIODS = 1000
"""Longest delay of a ``delay`` fault (1 s at 1 kHz): a frame held longer is lost in effect."""
KIND_FIELD = Field(str, choices=KINDS, doc="what the fault does")
_FROM = Field(int, default=0, minimum=0, maximum=MAX_RUN_CYCLES, doc="first cycle it acts on")
_TO = Field(
    int,
    default=None,
    minimum=0,
    maximum=MAX_RUN_CYCLES,
    doc="last cycle it acts on (default: the end); >= from_cycle",
)
_BUS: dict[str, Field] = {
    "kind": KIND_FIELD,
    "messages": Field(list, maxlen=MAX_MESSAGES, doc="DBC message names or {leg} patterns"),
    "direction": Field(str, choices=DIRECTIONS, doc="tx: sent by the emulator, rx: received"),
    "from_cycle": _FROM,
    "to_cycle": _TO,
    "probability": Field(
        float, default=1.0, minimum=0.0, exclusive_minimum=True, maximum=1.0, doc="per frame"
    ),
}
_LEG = Field(int, doc="leg (DBC leg number)")
_EVENT_CYCLE = Field(int, minimum=0, maximum=MAX_RUN_CYCLES, doc="cycle it happens at")
_MASS = PARAM_RANGES["platform.mass_kg"]
KIND_SCHEMAS: dict[str, dict[str, Field]] = {
    "drop": _BUS,
    "duplicate": _BUS,
    "corrupt": _BUS,
    "delay": {
        **_BUS,
        "delay_periods": Field(
            int, minimum=1, maximum=MAX_DELAY_PERIODS, doc="periods the frame is late"
        ),
    },
    "sensor_stuck": {"kind": KIND_FIELD, "leg": _LEG, "from_cycle": _FROM, "to_cycle": _TO},
    "sensor_noise": {
        "kind": KIND_FIELD,
        "leg": _LEG,
        "from_cycle": _FROM,
        "to_cycle": _TO,
        "sigma_m": Field(float, default=0.0, minimum=0.0, maximum=1.0, doc="m, 1 sigma"),
        "sigma_m_s": Field(float, default=0.0, minimum=0.0, maximum=10.0, doc="m/s, 1 sigma"),
    },
    "drive_fault": {
        "kind": KIND_FIELD,
        "leg": _LEG,
        "cycle": _EVENT_CYCLE,
        "code": Field(str, choices=tuple(DRIVE_FAULT_CODES), doc="EMCY error code"),
    },
    "payload": {
        "kind": KIND_FIELD,
        "cycle": _EVENT_CYCLE,
        "mass_kg": Field(
            float, default=None, minimum=_MASS.minimum, maximum=_MASS.maximum, doc="kg"
        ),
        "mass_factor": Field(
            float,
            default=None,
            minimum=0.0,
            maximum=1000.0,
            exclusive_minimum=True,
            doc="x the platform mass; the result within platform.mass_kg's range",
        ),
        "scale_inertia": Field(bool, default=True, doc="scale the inertia with the mass"),
    },
    "kill": {"kind": KIND_FIELD, "cycle": _EVENT_CYCLE},
}
PLAN_SCHEMA: dict[str, Field] = {
    "seed": Field(int, default=0, minimum=0, maximum=MAX_SEED, doc="seed of every random decision"),
    "fault": Field(list, default=[], maxlen=MAX_FAULTS, doc="the faults (array of tables)"),
}


def _emulator_sends(protocol: Protocol, name: str) -> bool:
    senders = protocol.database.get_message_by_name(name).senders
    return any(s.startswith(EMULATOR_SENDER_PREFIX) for s in senders)


def _bus_messages(
    name: str, patterns: list[Any], direction: str, protocol: Protocol
) -> tuple[tuple[str, ...], tuple[str, ...], frozenset[int]]:
    if not patterns:
        raise fail(name, patterns, "must name at least one message")
    expanded: list[str] = []
    ids: set[int] = set()
    for j, pattern in enumerate(patterns):
        item = f"{name}[{j}]"
        if not isinstance(pattern, str):
            raise fail(item, pattern, "must be a string")
        try:
            layouts = protocol.expand(pattern)
        except (EncodeError, KeyError, IndexError, ValueError) as exc:
            raise fail(item, pattern, f"names no message of the DBC {protocol.source}") from exc
        for layout in layouts:
            sent = _emulator_sends(protocol, layout.name)
            if direction == "tx" and not sent:
                raise fail(item, pattern, f"direction 'tx': the emulator never sends {layout.name}")
            if direction == "rx" and sent:
                raise fail(
                    item, pattern, f"direction 'rx': {layout.name} is sent by the emulator itself"
                )
            if layout.frame_id not in ids:
                ids.add(layout.frame_id)
                expanded.append(layout.name)
    return tuple(str(p) for p in patterns), tuple(expanded), frozenset(ids)


def _check_window(prefix: str, values: Mapping[str, Any]) -> None:
    to = values.get("to_cycle")
    if to is not None and to < values["from_cycle"]:
        raise fail(
            f"{prefix}to_cycle",
            to,
            f"must be >= from_cycle: got {to} < {values['from_cycle']} (to_cycle is before it)",
        )


def fault_from_config(
    index: int, table: Any, prefix: str, protocol: Protocol, legs: tuple[int, ...]
) -> Fault:
    if not isinstance(table, Mapping):
        raise fail(prefix.rstrip("."), table, "must be a table")
    if "kind" not in table:
        raise ConfigError(f"config '{prefix}kind': missing (required)")
    kind = KIND_FIELD.check(f"{prefix}kind", table["kind"])
    v = validate(table, KIND_SCHEMAS[kind], prefix)
    if "leg" in v and v["leg"] not in legs:
        raise fail(f"{prefix}leg", v["leg"], f"is not one of the DBC's legs {list(legs)}")
    if "from_cycle" in v:
        _check_window(prefix, v)
    if kind in BUS_KINDS:
        patterns, names, ids = _bus_messages(
            f"{prefix}messages", v["messages"], v["direction"], protocol
        )
        return BusFault(
            index,
            kind,
            patterns,
            names,
            ids,
            v["direction"],
            v["from_cycle"],
            v["to_cycle"],
            v["probability"],
            v.get("delay_periods", 0),
        )
    if kind == "sensor_stuck":
        return SensorStuck(index, v["leg"], v["from_cycle"], v["to_cycle"])
    if kind == "sensor_noise":
        if v["sigma_m"] == 0 and v["sigma_m_s"] == 0:
            raise fail(f"{prefix}sigma_m", 0.0, "and sigma_m_s are both 0 (no noise)")
        return SensorNoise(
            index, v["leg"], v["from_cycle"], v["sigma_m"], v["sigma_m_s"], v["to_cycle"]
        )
    if kind == "drive_fault":
        return DriveFault(index, v["leg"], v["cycle"], v["code"])
    if kind == "payload":
        if (v["mass_kg"] is None) == (v["mass_factor"] is None):
            raise fail(
                f"{prefix}mass_kg",
                v["mass_kg"],
                f"and mass_factor {v['mass_factor']!r}: give exactly one of them",
            )
        return PayloadChange(index, v["cycle"], v["mass_kg"], v["mass_factor"], v["scale_inertia"])
    return Kill(index, v["cycle"])
