"""The faults a :class:`plant_emulator.faults.FaultPlan` holds, one frozen dataclass per
kind (bus faults, sensor faults, events), their names and codes, and what an event needs of
the emulator node (:class:`FaultTarget`)."""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Any

from hil.protocol.cia402 import EmcyCode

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
