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

import math
import random
from collections.abc import Iterable, Mapping
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from hil.bounded_log import BoundedLog
from hil.errors import ConfigError
from hil.platform.errors import StateError
from hil.protocol.codec import Protocol
from hil.schema import fail, validate
from plant_emulator.fault_config import (
    KIND_SCHEMAS,
    MAX_DELAY_PERIODS,
    MAX_FAULTS,
    PLAN_SCHEMA,
    fault_from_config,
)
from plant_emulator.fault_kinds import (
    BUS_KINDS,
    DIRECTIONS,
    DRIVE_FAULT_CODES,
    EMULATOR_SENDER_PREFIX,
    EVENT_KINDS,
    KINDS,
    LOG_LIMIT,
    SENSOR_KINDS,
    BusFault,
    DriveFault,
    Event,
    Fault,
    FaultTarget,
    Kill,
    PayloadChange,
    SensorNoise,
    SensorStuck,
)
from plant_emulator.faulty_bus import FaultyBus, copy_message

__all__ = [
    "BUS_KINDS",
    "DIRECTIONS",
    "DRIVE_FAULT_CODES",
    "EMULATOR_SENDER_PREFIX",
    "EVENT_KINDS",
    "KINDS",
    "KIND_SCHEMAS",
    "LOG_LIMIT",
    "MAX_DELAY_PERIODS",
    "MAX_FAULTS",
    "PLAN_SCHEMA",
    "SENSOR_KINDS",
    "BusFault",
    "DriveFault",
    "Event",
    "Fault",
    "FaultPlan",
    "FaultTarget",
    "FaultyBus",
    "Kill",
    "PayloadChange",
    "SensorNoise",
    "SensorStuck",
]

FloatArray = NDArray[np.float64]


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
        self.faults: tuple[Fault, ...] = _checked_plan(faults, period_s)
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
        top = validate(table, PLAN_SCHEMA, f"{name}.")
        legs = protocol.legs
        faults = [
            fault_from_config(i, entry, f"{name}.fault[{i}].", protocol, legs)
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
                out = copy_message(msg)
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
        return [out] + [copy_message(out) for _ in range(copies - 1)], delay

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


def _checked_plan(faults: Iterable[Fault], period_s: object) -> tuple[Fault, ...]:
    """The plan's faults, refused unless numbered 0, 1, ... in order, with a period > 0."""
    if not (
        isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0
    ) or isinstance(period_s, bool):
        raise fail("period_s", period_s, "must be a finite number > 0")
    plan = tuple(faults)
    for i, f in enumerate(plan):
        if f.index != i:
            raise ConfigError(f"fault plan: fault {f.describe()!r} has index {f.index}, not {i}")
    return plan
