"""Seeded fault injection for the emulator: bus faults, sensor faults, drive faults, events.

A :class:`FaultPlan` is one run's list of faults, built from a TOML-style table and validated
with :mod:`hil.schema` (field, value and limit named in every refusal)::

    [faults]
    seed = 7

    [[faults.fault]]            # lose leg 2's feedback for 20 cycles
    kind = "drop"
    messages = ["FEEDBACK_FD_2"]
    direction = "tx"
    from_cycle = 100
    to_cycle = 119

    [[faults.fault]]            # every command frame 2 periods late, half of the time
    kind = "delay"
    messages = ["UNIT_{leg}"]
    direction = "rx"
    from_cycle = 200
    probability = 0.5
    delay_periods = 2

    [[faults.fault]]
    kind = "drive_fault"
    leg = 3
    cycle = 500
    code = "over_current"

Where the faults act:

* bus faults (``drop``, ``delay``, ``duplicate``, ``corrupt``) in a :class:`FaultyBus` that
  wraps the emulator's own python-can bus: ``tx`` faults in ``send()``, ``rx`` faults in
  ``recv()``. The cycle of a frame is ``round(timestamp / period_s)`` (every node stamps its
  frames with simulated time); a fault acts on cycles ``from_cycle .. to_cycle`` (inclusive).
* sensor faults (``sensor_stuck``, ``sensor_noise``) in :meth:`FaultPlan.feedback_filter`, the
  emulator node's ``feedback_filter`` hook (measured values, before encoding).
* events (``drive_fault``, ``payload``, ``kill``) in :meth:`FaultPlan.on_cycle`, the node's
  ``on_cycle`` hook (at each SYNC, before the commands are applied). An event fires once, at
  the first SYNC whose cycle is at or after its ``cycle`` (a lost SYNC does not lose it).

Determinism: every bus decision comes from one ``random.Random(seed)``, drawn in a fixed
order: per frame (in the order the frames pass the wrapper), per bus fault that matches it (in
plan order), one ``random()`` against the probability, and for a ``corrupt`` that fires one
``randrange`` for the bit. A ``drop`` that fires ends the frame's draws. Sensor noise has its
own generator per fault (``numpy.random.default_rng([seed, index])``), so adding a noise fault
does not change the bus decisions. Same plan + same traffic = same faults, on every run.

When a delayed frame goes out: a frame of cycle ``k`` delayed by ``d`` periods is due at cycle
``k + d``. It is released at the first moment the wrapper learns that a cycle ``>= k + d`` has
begun, whichever comes first:

1. :meth:`FaultyBus.release_due` ``(c)`` with ``c >= k + d`` -- :meth:`FaultPlan.on_cycle`
   calls it on every wrapper of the plan at each SYNC, before the node sends anything;
2. a frame of cycle ``>= k + d`` passing ``send()`` -- released just before that frame;
3. a frame of cycle ``>= k + d`` received by ``recv()`` -- released just before that frame.

A released ``tx`` frame is sent on the wrapped bus; a released ``rx`` frame is returned by the
next ``recv()`` calls, before any frame received after it. Several due frames go out in order
of due cycle, then of arrival. A released frame carries the time stamp of the cycle it was
released in (when it appeared on the bus) and its original payload, so its alive counter is
old: the receiver's :class:`~hil.protocol.codec.Decoder` rejects it as ``stale`` once a newer
frame of its identifier has arrived (``d >= 2``), and the frame after the gap is accepted with
``lost`` frames counted; a frame delayed by one period arrives before its successor and is
accepted, one period late (its time stamp shows it). Frames still held at ``shutdown()`` are
never sent (logged).

``corrupt`` flips one seeded bit of the payload (the CRC byte included): an E2E-protected
frame is then rejected as ``bad_crc`` (CRC-8 detects every single-bit error); a frame without
E2E (NMT, heartbeats) passes with wrong data. ``duplicate`` sends/delivers the frame twice back
to back: the receiver rejects the second as ``stale``. Nothing here mutates a caller's
``can.Message``: every altered frame is a copy.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import time
import typing
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from hil.bounded_log import BoundedLog
from hil.errors import ConfigError, EncodeError
from hil.platform.errors import StateError
from hil.platform.params import MAX_SEED
from hil.platform.params import RANGES as PARAM_RANGES
from hil.protocol.cia402 import EmcyCode
from hil.protocol.codec import Protocol
from hil.protocol.profiles import MAX_MESSAGES
from hil.schema import MAX_RUN_CYCLES, Field, fail, validate

FloatArray = NDArray[np.float64]

BUS_KINDS = ("drop", "delay", "duplicate", "corrupt")
SENSOR_KINDS = ("sensor_stuck", "sensor_noise")
EVENT_KINDS = ("drive_fault", "payload", "kill")
KINDS = BUS_KINDS + SENSOR_KINDS + EVENT_KINDS
DIRECTIONS = ("tx", "rx")
DRIVE_FAULT_CODES: dict[str, EmcyCode] = {
    "over_current": EmcyCode.OVER_CURRENT,
    "over_temperature": EmcyCode.DRIVE_TEMPERATURE,
    "sensor": EmcyCode.SENSOR,
}
EMULATOR_SENDER_PREFIX = "DRIVE_"
"""DBC nodes the emulator plays (DRIVE_1..6): a ``tx`` fault must name a message they send,
an ``rx`` fault one they do not."""
LOG_LIMIT = 1000
"""Entries kept at each end of :attr:`FaultPlan.log` (the first and the last; those between
are only counted, ``log_dropped``; ``counts`` has every action per fault)."""


# --- the faults ---------------------------------------------------------------------------
@dataclass(frozen=True)
class BusFault:
    """``drop`` / ``delay`` / ``duplicate`` / ``corrupt`` of some messages in one direction."""

    index: int
    kind: str
    patterns: tuple[str, ...]  # as configured (``"UNIT_{leg}"``)
    messages: tuple[str, ...]  # expanded DBC names
    frame_ids: frozenset[int]
    direction: str
    from_cycle: int
    to_cycle: int | None
    probability: float
    delay_periods: int = 0

    def active(self, cycle: int) -> bool:
        return self.from_cycle <= cycle and (self.to_cycle is None or cycle <= self.to_cycle)

    def describe(self) -> str:
        until = "the end" if self.to_cycle is None else f"cycle {self.to_cycle}"
        what = {
            "drop": "drop",
            "delay": f"delay by {self.delay_periods} period(s)",
            "duplicate": "duplicate",
            "corrupt": "flip one bit of",
        }[self.kind]
        chance = "" if self.probability == 1.0 else f" with probability {self.probability:g}"
        way = "sent by" if self.direction == "tx" else "received by"
        return (
            f"{what} {', '.join(self.patterns)} ({way} the emulator){chance}, "
            f"cycle {self.from_cycle} to {until}"
        )


@dataclass(frozen=True)
class SensorStuck:
    """The leg's reported position and velocity freeze at their values of ``from_cycle``."""

    index: int
    leg: int
    from_cycle: int
    to_cycle: int | None = None
    kind: str = "sensor_stuck"

    def active(self, cycle: int) -> bool:
        return self.from_cycle <= cycle and (self.to_cycle is None or cycle <= self.to_cycle)

    def describe(self) -> str:
        until = "" if self.to_cycle is None else f" to cycle {self.to_cycle}"
        return f"leg {self.leg} sensor stuck from cycle {self.from_cycle}{until}"


@dataclass(frozen=True)
class SensorNoise:
    """Seeded Gaussian noise on the leg's reported position and velocity."""

    index: int
    leg: int
    from_cycle: int
    sigma_m: float
    sigma_m_s: float
    to_cycle: int | None = None
    kind: str = "sensor_noise"

    def active(self, cycle: int) -> bool:
        return self.from_cycle <= cycle and (self.to_cycle is None or cycle <= self.to_cycle)

    def describe(self) -> str:
        until = "" if self.to_cycle is None else f" to cycle {self.to_cycle}"
        return (
            f"leg {self.leg} sensor noise sigma {self.sigma_m:g} m, {self.sigma_m_s:g} m/s "
            f"from cycle {self.from_cycle}{until}"
        )


@dataclass(frozen=True)
class DriveFault:
    """The leg's drive faults (CiA 402 fault reaction, EMCY with ``code``) at ``cycle``."""

    index: int
    leg: int
    cycle: int
    code_name: str
    kind: str = "drive_fault"

    @property
    def code(self) -> EmcyCode:
        return DRIVE_FAULT_CODES[self.code_name]

    def describe(self) -> str:
        return (
            f"leg {self.leg} drive fault {self.code_name} (EMCY 0x{int(self.code):04X}) "
            f"at cycle {self.cycle}"
        )


@dataclass(frozen=True)
class PayloadChange:
    """The platform mass becomes ``mass_kg`` (or ``mass_factor`` times its mass then)."""

    index: int
    cycle: int
    mass_kg: float | None
    mass_factor: float | None
    scale_inertia: bool = True
    kind: str = "payload"

    def describe(self) -> str:
        mass = f"{self.mass_kg:g} kg" if self.mass_kg is not None else f"x{self.mass_factor:g}"
        inertia = "inertia scaled" if self.scale_inertia else "inertia kept"
        return f"platform mass {mass} ({inertia}) at cycle {self.cycle}"


@dataclass(frozen=True)
class Kill:
    """The emulator process dies at ``cycle`` (no more frames from any drive)."""

    index: int
    cycle: int
    kind: str = "kill"

    def describe(self) -> str:
        return f"emulator killed at cycle {self.cycle}"


Fault = BusFault | SensorStuck | SensorNoise | DriveFault | PayloadChange | Kill
Event = DriveFault | PayloadChange | Kill


class _Plant(typing.Protocol):
    params: Any

    def set_payload(self, mass_kg: float, *, scale_inertia: bool = True) -> None: ...


class _Driven(typing.Protocol):
    @property
    def plant(self) -> _Plant: ...


class FaultTarget(typing.Protocol):
    """What :meth:`FaultPlan.on_cycle` needs of the emulator node."""

    @property
    def driven(self) -> _Driven: ...

    def inject_drive_fault(self, leg: int, code: EmcyCode) -> None: ...

    def kill(self) -> None: ...


# --- configuration ---------------------------------------------------------------------------
MAX_FAULTS = 1000
"""Most entries of ``[[faults.fault]]`` in one plan."""
MAX_DELAY_PERIODS = 1000
"""Longest delay of a ``delay`` fault (1 s at 1 kHz): a frame held longer is lost in effect."""
_KIND = Field(str, choices=KINDS, doc="what the fault does")
_FROM = Field(int, default=0, minimum=0, maximum=MAX_RUN_CYCLES, doc="first cycle it acts on")
_TO = Field(
    int,
    default=None,
    minimum=0,
    maximum=MAX_RUN_CYCLES,
    doc="last cycle it acts on (default: the end); >= from_cycle",
)
_BUS: dict[str, Field] = {
    "kind": _KIND,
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
_SCHEMAS: dict[str, dict[str, Field]] = {
    "drop": _BUS,
    "duplicate": _BUS,
    "corrupt": _BUS,
    "delay": {
        **_BUS,
        "delay_periods": Field(
            int, minimum=1, maximum=MAX_DELAY_PERIODS, doc="periods the frame is late"
        ),
    },
    "sensor_stuck": {"kind": _KIND, "leg": _LEG, "from_cycle": _FROM, "to_cycle": _TO},
    "sensor_noise": {
        "kind": _KIND,
        "leg": _LEG,
        "from_cycle": _FROM,
        "to_cycle": _TO,
        "sigma_m": Field(float, default=0.0, minimum=0.0, maximum=1.0, doc="m, 1 sigma"),
        "sigma_m_s": Field(float, default=0.0, minimum=0.0, maximum=10.0, doc="m/s, 1 sigma"),
    },
    "drive_fault": {
        "kind": _KIND,
        "leg": _LEG,
        "cycle": _EVENT_CYCLE,
        "code": Field(str, choices=tuple(DRIVE_FAULT_CODES), doc="EMCY error code"),
    },
    "payload": {
        "kind": _KIND,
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
    "kill": {"kind": _KIND, "cycle": _EVENT_CYCLE},
}
_PLAN: dict[str, Field] = {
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


def _fault_from_config(
    index: int, table: Any, prefix: str, protocol: Protocol, legs: tuple[int, ...]
) -> Fault:
    if not isinstance(table, Mapping):
        raise fail(prefix.rstrip("."), table, "must be a table")
    if "kind" not in table:
        raise ConfigError(f"config '{prefix}kind': missing (required)")
    kind = _KIND.check(f"{prefix}kind", table["kind"])
    v = validate(table, _SCHEMAS[kind], prefix)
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


# --- the plan -----------------------------------------------------------------------------
class FaultPlan:
    """One run's seeded faults, the emulator-side hooks that apply them, and what they did.

    ``log`` lists ``(cycle, what happened)`` in order; ``counts[i]`` is how often fault ``i``
    acted (frames affected, cycles filtered, events fired).
    """

    def __init__(
        self,
        faults: Iterable[Fault],
        *,
        seed: int = 0,
        period_s: float,
        protocol: Protocol,
    ) -> None:
        if not (
            isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0
        ) or isinstance(period_s, bool):
            raise fail("period_s", period_s, "must be a finite number > 0")
        self.faults: tuple[Fault, ...] = tuple(faults)
        for i, f in enumerate(self.faults):
            if f.index != i:
                raise ConfigError(
                    f"fault plan: fault {f.describe()!r} has index {f.index}, not {i}"
                )
        self.seed = seed
        self.period_s = float(period_s)
        self.protocol = protocol
        self.legs: tuple[int, ...] = protocol.legs
        self.log: BoundedLog[tuple[int, str]] = BoundedLog(LOG_LIMIT, LOG_LIMIT)
        self.counts: list[int] = [0] * len(self.faults)
        self._rng = random.Random(seed)
        self._bus_faults: dict[str, dict[int, list[BusFault]]] = {d: {} for d in DIRECTIONS}
        for f in self.faults:
            if isinstance(f, BusFault):
                for fid in sorted(f.frame_ids):
                    self._bus_faults[f.direction].setdefault(fid, []).append(f)
        self._sensor = [f for f in self.faults if isinstance(f, SensorStuck | SensorNoise)]
        self._noise_rng = {
            f.index: np.random.default_rng([seed, f.index])
            for f in self.faults
            if isinstance(f, SensorNoise)
        }
        self._stuck: dict[int, tuple[float, float]] = {}
        self._ended: set[int] = set()
        self._events: list[Event] = sorted(
            (f for f in self.faults if isinstance(f, DriveFault | PayloadChange | Kill)),
            key=lambda f: (f.cycle, f.index),
        )
        self._fired: set[int] = set()
        self.killed = False
        self._buses: list[FaultyBus] = []

    @classmethod
    def from_config(
        cls,
        table: Mapping[str, Any] | None,
        *,
        period_s: float,
        protocol: Protocol,
        name: str = "faults",
    ) -> FaultPlan:
        """Build from ``{"seed": 7, "fault": [{...}, ...]}`` (the ``[faults]`` TOML table);
        refuses an unknown key, a wrong type, a value out of range or a message not in the DBC
        with a :class:`~hil.errors.ConfigError` naming e.g. ``faults.fault[2].probability``."""
        top = validate(table, _PLAN, f"{name}.")
        legs = protocol.legs
        faults = [
            _fault_from_config(i, entry, f"{name}.fault[{i}].", protocol, legs)
            for i, entry in enumerate(top["fault"])
        ]
        return cls(faults, seed=top["seed"], period_s=period_s, protocol=protocol)

    # --- reporting -------------------------------------------------------------------------
    @property
    def log_dropped(self) -> int:
        """Log entries counted but not kept (between the first and the last ``LOG_LIMIT``)."""
        return self.log.dropped

    def describe(self) -> list[str]:
        """One line per fault: ``fault[i] <kind>: <what it does>``."""
        return [f"fault[{f.index}] {f.kind}: {f.describe()}" for f in self.faults]

    def counters(self) -> dict[str, int]:
        """How often each fault acted, keyed by its :meth:`describe` line."""
        return dict(zip(self.describe(), self.counts, strict=True))

    def _record(self, fault: Fault | None, cycle: int, text: str) -> None:
        if fault is not None:
            self.counts[fault.index] += 1
        self.log.append((cycle, text if fault is None else f"fault[{fault.index}] {text}"))

    def _name(self, frame_id: int) -> str:
        layout = self.protocol.by_id(frame_id)
        return f"0x{frame_id:03X}" if layout is None else layout.name

    # --- bus faults (used by FaultyBus) ------------------------------------------------------
    def cycle_of(self, msg: can.Message) -> int:
        """The control cycle a frame belongs to: its simulated time stamp over the period."""
        return round(msg.timestamp / self.period_s)

    def _apply(
        self, direction: str, msg: can.Message, cycle: int
    ) -> tuple[list[can.Message], int] | None:
        """``None``: the frame passes untouched; else the copies to emit and their delay in
        periods (0: now). An empty list: dropped."""
        candidates = self._bus_faults[direction].get(msg.arbitration_id)
        if not candidates or msg.is_extended_id:
            return None
        out: can.Message | None = None
        copies = 1
        delay = 0
        name = self._name(msg.arbitration_id)
        rng = self._rng
        for fault in candidates:
            if not fault.active(cycle):
                continue
            if not rng.random() < fault.probability:
                continue
            if fault.kind == "drop":
                self._record(fault, cycle, f"drop: {name} {direction} of cycle {cycle} lost")
                return [], 0
            if out is None:
                out = _copy(msg)
            if fault.kind == "corrupt":
                nbits = len(out.data) * 8
                if nbits == 0:
                    self._record(fault, cycle, f"corrupt: {name} {direction} has no payload")
                    continue
                bit = rng.randrange(nbits)
                out.data[bit // 8] ^= 1 << (bit % 8)
                self._record(
                    fault, cycle, f"corrupt: {name} {direction} of cycle {cycle}, bit {bit} flipped"
                )
            elif fault.kind == "duplicate":
                copies += 1
                self._record(fault, cycle, f"duplicate: {name} {direction} of cycle {cycle}")
            else:  # delay: the longest of several wins
                delay = max(delay, fault.delay_periods)
                self._record(
                    fault,
                    cycle,
                    f"delay: {name} {direction} of cycle {cycle} held for "
                    f"{fault.delay_periods} period(s), due at cycle {cycle + fault.delay_periods}",
                )
        if out is None:
            return None
        return [out] + [_copy(out) for _ in range(copies - 1)], delay

    def wrap(self, bus: can.BusABC) -> FaultyBus:
        """``FaultyBus(bus, self)``: the emulator's bus with this plan's bus faults."""
        return FaultyBus(bus, self)

    # --- the emulator node's hooks --------------------------------------------------------
    def feedback_filter(
        self, cycle: int, pos: FloatArray, vel: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The node's ``feedback_filter`` hook: the sensor faults on the measured leg position
        and velocity (arrays in the order of the DBC's legs). Returns new arrays."""
        pos = np.array(pos, dtype=float)
        vel = np.array(vel, dtype=float)
        n = len(self.legs)
        if pos.shape != (n,) or vel.shape != (n,):
            raise StateError(
                f"feedback_filter: expected {n} positions and velocities (legs "
                f"{list(self.legs)}), got shapes {pos.shape} and {vel.shape}"
            )
        for fault in self._sensor:
            i = self.legs.index(fault.leg)
            if not fault.active(cycle):
                ended = fault.to_cycle is not None and cycle > fault.to_cycle
                if ended and self.counts[fault.index] and fault.index not in self._ended:
                    self._ended.add(fault.index)
                    self._record(
                        None, cycle, f"fault[{fault.index}] {fault.kind}: leg {fault.leg} ends"
                    )
                continue
            if isinstance(fault, SensorStuck):
                held = self._stuck.get(fault.index)
                if held is None:
                    held = self._stuck[fault.index] = (float(pos[i]), float(vel[i]))
                    self._record(
                        fault,
                        cycle,
                        f"sensor_stuck: leg {fault.leg} frozen at {held[0]!r} m, {held[1]!r} m/s",
                    )
                else:
                    self.counts[fault.index] += 1
                pos[i], vel[i] = held
            else:
                noise = self._noise_rng[fault.index].normal(0.0, (fault.sigma_m, fault.sigma_m_s))
                if self.counts[fault.index] == 0:
                    self._record(fault, cycle, f"sensor_noise: leg {fault.leg} noise starts")
                else:
                    self.counts[fault.index] += 1
                pos[i] += noise[0]
                vel[i] += noise[1]
        return pos, vel

    def on_cycle(self, cycle: int, node: FaultTarget) -> None:
        """The node's ``on_cycle`` hook (each SYNC, before commands are applied): releases the
        delayed frames due at ``cycle`` on every :class:`FaultyBus` of this plan, then fires
        the events due (each once, at the first SYNC at or after its cycle, in cycle then
        plan order). After a ``kill`` it does nothing (the emulator is dead). Errors of the
        node or the plant propagate."""
        if self.killed:
            return
        for bus in tuple(self._buses):
            bus.release_due(cycle)
        for event in self._events:
            if event.cycle > cycle:
                break
            if event.index in self._fired:
                continue
            self._fired.add(event.index)
            if isinstance(event, DriveFault):
                node.inject_drive_fault(event.leg, event.code)
                self._record(event, cycle, f"drive_fault: {event.describe()}")
            elif isinstance(event, PayloadChange):
                plant = node.driven.plant
                old = float(plant.params.platform_mass_kg)
                mass = (
                    event.mass_kg if event.mass_kg is not None else old * (event.mass_factor or 1)
                )
                plant.set_payload(mass, scale_inertia=event.scale_inertia)
                self._record(
                    event,
                    cycle,
                    f"payload: platform mass {old:g} kg -> {mass:g} kg "
                    f"({'inertia scaled' if event.scale_inertia else 'inertia kept'})",
                )
            else:
                self._record(event, cycle, "kill: emulator killed")
                self.killed = True
                node.kill()
                return

    def _attach(self, bus: FaultyBus) -> None:
        self._buses.append(bus)

    def _detach(self, bus: FaultyBus) -> None:
        if bus in self._buses:
            self._buses.remove(bus)


def _copy(msg: can.Message, timestamp: float | None = None) -> can.Message:
    out = can.Message(
        timestamp=msg.timestamp if timestamp is None else timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=msg.dlc,
        data=bytearray(msg.data),
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )
    return out


# --- the bus --------------------------------------------------------------------------------
class FaultyBus(can.BusABC):
    """A python-can bus around the emulator's bus, applying a plan's bus faults.

    ``tx`` faults act in :meth:`send`, ``rx`` faults in :meth:`recv`; everything else is the
    wrapped bus' (filters are applied to it). The wrapper owns the wrapped bus:
    :meth:`shutdown` (idempotent) closes both. Single-threaded, like the lock-step loop: a
    delayed frame is released by traffic or :meth:`release_due`, never by a timer (see the
    module docstring for exactly when).
    """

    def __init__(
        self, bus: can.BusABC, plan: FaultPlan, period_s: float | None = None, **kwargs: object
    ) -> None:
        self.wrapped = bus
        self.plan = plan
        if period_s is None:
            period_s = plan.period_s
        if not (isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0):
            raise fail("period_s", period_s, "must be a finite number > 0")
        if period_s != plan.period_s:
            raise fail("period_s", period_s, f"differs from the plan's period {plan.period_s}")
        self.period_s = float(period_s)
        self.cycle = -1  # the latest cycle the wrapper has seen
        self._held: list[tuple[int, int, str, can.Message]] = []  # heap: (due, seq, dir, msg)
        self._seq = itertools.count()
        self._ready: deque[can.Message] = deque()
        self.channel_info = f"faulty {bus.channel_info}"
        self._can_protocol = bus.protocol
        super().__init__(channel=bus.channel_info, can_filters=bus.filters, **kwargs)
        plan._attach(self)

    # --- BusABC ----------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the ``tx`` faults (the frame's cycle first releases what is due)."""
        cycle = self.plan.cycle_of(msg)
        self._advance(cycle)
        out = self.plan._apply("tx", msg, cycle)
        if out is None:
            self.wrapped.send(msg, timeout)
            return
        copies, delay = out
        if delay:
            for copy in copies:
                heapq.heappush(self._held, (cycle + delay, next(self._seq), "tx", copy))
            return
        for copy in copies:
            self.wrapped.send(copy, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # A frame that a fault drops or holds does not end the call: the next one is read (a
        # lock-step drain with timeout=0 must not stop while frames wait).
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._ready:
                return self._ready.popleft(), True
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.wrapped.recv(remaining)
            if msg is None:
                return None, True
            cycle = self.plan.cycle_of(msg)
            self._advance(cycle)
            out = self.plan._apply("rx", msg, cycle)
            if out is None:
                if not self._ready:
                    return msg, True
                self._ready.append(msg)
                continue
            copies, delay = out
            if delay:
                for copy in copies:
                    heapq.heappush(self._held, (cycle + delay, next(self._seq), "rx", copy))
            else:
                self._ready.extend(copies)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self.wrapped.set_filters(filters)

    def flush_tx_buffer(self) -> None:
        self.wrapped.flush_tx_buffer()

    @property
    def state(self) -> can.BusState:
        return self.wrapped.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.wrapped.state = new_state

    def fileno(self) -> int:
        return self.wrapped.fileno()

    def shutdown(self) -> None:
        """Close the wrapper and the wrapped bus; frames still held are never sent (logged)."""
        if self._is_shutdown:
            return
        try:
            if self._held:
                self.plan._record(
                    None,
                    max(self.cycle, 0),
                    f"{len(self._held)} delayed frame(s) never released (bus shut down)",
                )
            self._held.clear()
            self._ready.clear()
            self.plan._detach(self)
            super().shutdown()
        finally:
            self.wrapped.shutdown()

    def __enter__(self) -> FaultyBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.shutdown()

    # --- delayed frames --------------------------------------------------------------------
    @property
    def held(self) -> int:
        """Delayed frames not yet released."""
        return len(self._held)

    def release_due(self, cycle: int) -> int:
        """Cycle ``cycle`` has begun: send (tx) or queue for :meth:`recv` (rx) every delayed
        frame due at or before it. Returns how many were released."""
        return self._advance(cycle)

    def _advance(self, cycle: int) -> int:
        if cycle > self.cycle:
            self.cycle = cycle
        now = self.cycle
        released = 0
        while self._held and self._held[0][0] <= now:
            due, _, direction, msg = heapq.heappop(self._held)
            out = _copy(msg, timestamp=now * self.period_s)  # on the bus now
            name = self.plan._name(msg.arbitration_id)
            late = f"{name} {direction} of cycle {self.plan.cycle_of(msg)}"
            self.plan._record(None, now, f"delayed frame released: {late} (due at cycle {due})")
            released += 1
            if direction == "tx":
                self.wrapped.send(out)
            else:
                self._ready.append(out)
        return released


__all__ = [
    "BUS_KINDS",
    "DRIVE_FAULT_CODES",
    "KINDS",
    "BusFault",
    "DriveFault",
    "Fault",
    "FaultPlan",
    "FaultTarget",
    "FaultyBus",
    "Kill",
    "PayloadChange",
    "SensorNoise",
    "SensorStuck",
]
