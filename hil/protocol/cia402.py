"""CiA 402 drive profile facts shared by the controller and the emulated drives.

The state machine is data (the habit of canopen's ``BaseNode402``): :data:`TRANSITIONS` maps
``(state, command)`` to the next state; states decode from the statusword with the masks of
CiA 402 (shared/reference/can-conventions.md). Only the low byte of the controlword and of the
statusword travels on this bus (see the DBC comments), which is all the masks need.

Statusword bits set by the emulated drives besides the state bits: bit 4 "voltage enabled"
(the emulated DC link is always on) and bit 7 "warning" (a command was missing at the last
SYNC). Decoding uses the CiA 402 masks, so a real drive that sets other bits decodes the same.
"""

from __future__ import annotations

import enum


class State(enum.Enum):
    """CiA 402 power state machine states: value = (statusword mask, masked value)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def statusword(self) -> int:
        """The state bits of the statusword (bits 0..3, 5, 6)."""
        return self.value[1]

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


STATUS_VOLTAGE_ENABLED = 0x10
STATUS_WARNING = 0x80

# Mask order matters: the 0x6F states are tested before the 0x4F ones they would also match.
_DECODE_ORDER = (
    State.OPERATION_ENABLED,
    State.SWITCHED_ON,
    State.READY_TO_SWITCH_ON,
    State.QUICK_STOP_ACTIVE,
    State.FAULT_REACTION_ACTIVE,
    State.FAULT,
    State.SWITCH_ON_DISABLED,
    State.NOT_READY_TO_SWITCH_ON,
)


def _decode(statusword: int) -> State | None:
    for state in _DECODE_ORDER:
        mask, value = state.value
        if statusword & mask == value:
            return state
    return None


_BY_LOW_BYTE = tuple(_decode(sw) for sw in range(256))


def state_from_statusword(statusword: int) -> State | None:
    """The state a statusword reports; ``None`` for a combination CiA 402 does not define
    (the masks only look at the low byte: a table of its 256 values, for the 1 kHz path)."""
    return _BY_LOW_BYTE[statusword & 0xFF]


def statusword(state: State, *, warning: bool = False) -> int:
    """Statusword low byte an emulated drive reports in ``state`` (voltage enabled set)."""
    return state.statusword | STATUS_VOLTAGE_ENABLED | (STATUS_WARNING if warning else 0)


class Command(enum.Enum):
    """Device control commands of the controlword (CiA 402 table; bit 7 = fault reset)."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"  # also "switch on + enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


CONTROLWORD: dict[Command, int] = {
    Command.SHUTDOWN: 0x06,
    Command.SWITCH_ON: 0x07,  # in operation enabled: "disable operation"
    Command.ENABLE_OPERATION: 0x0F,
    Command.DISABLE_VOLTAGE: 0x00,
    Command.QUICK_STOP: 0x02,
    Command.FAULT_RESET: 0x80,
}
FAULT_RESET_BIT = 0x80


def command_from_controlword(controlword: int, previous: int = 0) -> Command | None:
    """Decode a controlword (bits 0..3, 7) as CiA 402 does; ``previous`` is the controlword of
    the frame before (fault reset is the rising edge of bit 7). ``None``: no defined command
    (e.g. bit 7 held high without an edge)."""
    if controlword & FAULT_RESET_BIT:
        return Command.FAULT_RESET if not previous & FAULT_RESET_BIT else None
    if controlword & 0x02 == 0:
        return Command.DISABLE_VOLTAGE  # x x x x x x 0 x
    if controlword & 0x06 == 0x02:
        return Command.QUICK_STOP  # x x x x x 0 1 x
    if controlword & 0x07 == 0x06:
        return Command.SHUTDOWN  # x x x x x 1 1 0
    if controlword & 0x0F == 0x07:
        return Command.SWITCH_ON  # x x x x 0 1 1 1
    return Command.ENABLE_OPERATION  # x x x x 1 1 1 1


S = State
C = Command
TRANSITIONS: dict[tuple[State, Command], State] = {
    # (CiA 402 transition number in the comment)
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): S.SWITCHED_ON,  # 3 (then 4 on the next one)
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.OPERATION_ENABLED, C.SWITCH_ON): S.SWITCHED_ON,  # 5 (disable operation)
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.FAULT, C.FAULT_RESET): S.SWITCH_ON_DISABLED,  # 15
}
"""Transitions caused by a controlword. The automatic ones are the drive's: 0/1 (start-up to
switch on disabled), 12 (quick stop complete, quick-stop option code 2), 13 (any state to
fault reaction active on a fault), 14 (fault reaction complete to fault). Transition 16 (quick
stop active back to operation enabled) is not offered: option code 2 leaves quick stop only
through switch on disabled."""
del S, C


def next_state(state: State, command: Command | None) -> State:
    """The state after ``command`` in ``state`` (unchanged if the table has no such entry)."""
    if command is None:
        return state
    return TRANSITIONS.get((state, command), state)


ENABLE_SEQUENCE: dict[State, Command] = {
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    State.SWITCHED_ON: Command.ENABLE_OPERATION,
    State.OPERATION_ENABLED: Command.ENABLE_OPERATION,
}
"""What a master sends, per reported state, to bring a drive to operation enabled."""


class EmcyCode(enum.IntEnum):
    """CiA 301 / CiA 402 emergency error codes the emulated drives produce."""

    NO_ERROR = 0x0000  # error reset
    OVER_CURRENT = 0x2310
    DRIVE_TEMPERATURE = 0x4310
    SENSOR = 0x7300
    COMMUNICATION = 0x8100  # SYNC timeout
    RPDO_TIMEOUT = 0x8250
    REFERENCE_LIMIT = 0x8612
    DEVICE_SPECIFIC = 0xFF00


class ErrorRegister(enum.IntFlag):
    """CiA 301 error register (object 0x1001) bits."""

    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    PROFILE = 0x20
    MANUFACTURER = 0x80


class EmcyReason(enum.IntEnum):
    """Manufacturer reason byte of EMCY (the DBC's VAL_ table)."""

    NONE = 0
    COMMAND_TIMEOUT = 1
    SYNC_TIMEOUT = 2
    INJECTED_FAULT = 3
    STROKE_LIMIT = 4
