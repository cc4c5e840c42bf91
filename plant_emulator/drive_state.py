"""The CiA 402 power state machine of one emulated drive, and what the drive does in each state.

Transitions caused by the controlword come from :data:`hil.protocol.cia402.TRANSITIONS` (the
table is the spec); the drive's own (automatic) transitions are the table
:data:`AUTOMATIC` here, keyed by ``(state, event)``:

========================  ======================================================================
state                     what the emulated drive does physically
========================  ======================================================================
not ready to switch on    boot: brake engaged, no force. Left on the NMT start (transition 0/1).
switch on disabled        brake engaged, no force (the state after start-up, a quick stop, a
                          fault reset, a "disable voltage").
ready to switch on        brake engaged, no force.
switched on               brake engaged, no force.
operation enabled         mode 10 (CST): the commanded force is applied (zero-order hold,
                          saturation, lag), brake released -- except during the first
                          ``drive.brake_release_s`` (at least one period) after entering the
                          state, when the brake still holds while the drive already pushes.
                          Any other mode: force 0, brake engaged. Watchdogs armed.
quick stop active         the drive decelerates its leg at ``drive.quick_stop_decel_m_s2``
                          (force up to ``force_limit_n``); once ``|leg velocity| < 1 mm/s`` it
                          engages the brake and goes to switch on disabled (option code 2).
fault reaction active     the same ramp as the quick stop, then the brake, then fault.
fault                     brake engaged, no force; left by a fault reset (rising bit 7).
========================  ======================================================================

The physics of the brake and the ramp is :mod:`plant_emulator.brake`; the node
(:mod:`plant_emulator.node`) runs one :class:`DriveStateMachine` per drive.
"""

from __future__ import annotations

import enum

from hil.protocol.cia402 import Command, State, command_from_controlword, next_state


class Event(enum.Enum):
    """What the drive itself notices (the automatic transitions of CiA 402)."""

    BOOT_COMPLETE = "boot complete"  # NMT start received (transition 0/1)
    FAULT = "fault"  # watchdog, stroke limit, injected fault (transition 13)
    ABORT_QUICK_STOP = "abort quick stop"  # watchdog with abort connection = quick stop (11)
    FAULT_REACTION_COMPLETE = "fault reaction complete"  # leg stopped, brake on (14)
    QUICK_STOP_COMPLETE = "quick stop complete"  # leg stopped, brake on (12, option code 2)


AUTOMATIC: dict[tuple[State, Event], State] = {
    (State.NOT_READY_TO_SWITCH_ON, Event.BOOT_COMPLETE): State.SWITCH_ON_DISABLED,
    **{
        (s, Event.FAULT): State.FAULT_REACTION_ACTIVE
        for s in State
        if s not in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    },
    (State.OPERATION_ENABLED, Event.ABORT_QUICK_STOP): State.QUICK_STOP_ACTIVE,
    (State.FAULT_REACTION_ACTIVE, Event.FAULT_REACTION_COMPLETE): State.FAULT,
    (State.QUICK_STOP_ACTIVE, Event.QUICK_STOP_COMPLETE): State.SWITCH_ON_DISABLED,
}
"""The drive's own transitions; an event with no entry leaves the state unchanged."""

RAMP_STATES = frozenset({State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE})
"""States in which the drive decelerates its leg before braking."""

RAMP_COMPLETE: dict[State, Event] = {
    State.QUICK_STOP_ACTIVE: Event.QUICK_STOP_COMPLETE,
    State.FAULT_REACTION_ACTIVE: Event.FAULT_REACTION_COMPLETE,
}


_TRANSITION_CACHE_LIMIT = 4096
"""Entries kept in :data:`_TRANSITIONS`; beyond (random controlwords, fuzzing) the table is
consulted directly."""
_TRANSITIONS: dict[tuple[str, int, int], tuple[Command | None, State]] = {}
"""``(state name, controlword, previous controlword) -> (command, next state)``, filled from
:func:`command_from_controlword` and :func:`next_state` as met: a per-cycle lookup whose key
hashes in C (an Enum member's ``__hash__`` is Python code)."""


class DriveStateMachine:
    """One drive's CiA 402 state: controlwords and events in, state out.

    ``previous_controlword`` is the controlword of the last command frame processed: a fault
    reset is its rising bit 7 (:func:`~hil.protocol.cia402.command_from_controlword`).
    """

    def __init__(self, state: State = State.NOT_READY_TO_SWITCH_ON) -> None:
        self.state = state
        self.previous_controlword = 0

    def controlword(self, controlword: int) -> Command | None:
        """Process the controlword of one command frame; returns the decoded command."""
        key = (self.state._name_, controlword, self.previous_controlword)
        entry = _TRANSITIONS.get(key)
        if entry is None:
            command = command_from_controlword(controlword, self.previous_controlword)
            entry = (command, next_state(self.state, command))
            if len(_TRANSITIONS) < _TRANSITION_CACHE_LIMIT:
                _TRANSITIONS[key] = entry
        self.previous_controlword = controlword
        self.state = entry[1]
        return entry[0]

    def event(self, event: Event) -> bool:
        """Apply an automatic transition; ``True`` if the state changed."""
        new = AUTOMATIC.get((self.state, event))
        if new is None:
            return False
        self.state = new
        return True

    @property
    def enabled(self) -> bool:
        return self.state is State.OPERATION_ENABLED

    @property
    def ramping(self) -> bool:
        return self.state in RAMP_STATES
