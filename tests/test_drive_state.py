"""The CiA 402 state machine of one emulated drive: table-driven, automatic transitions."""

from __future__ import annotations

import pytest

from hil.protocol.cia402 import CONTROLWORD, TRANSITIONS, Command, State
from plant_emulator.drive_state import RAMP_STATES, DriveStateMachine, Event

S = State


def test_a_drive_boots_not_ready_and_the_nmt_start_disables_it() -> None:
    d = DriveStateMachine()
    assert d.state is S.NOT_READY_TO_SWITCH_ON
    assert d.controlword(0x06) is Command.SHUTDOWN
    assert d.state is S.NOT_READY_TO_SWITCH_ON  # no command leaves boot
    assert d.event(Event.BOOT_COMPLETE)
    assert d.state is S.SWITCH_ON_DISABLED
    assert not d.event(Event.BOOT_COMPLETE)  # only once


def test_the_enable_handshake() -> None:
    d = DriveStateMachine(S.SWITCH_ON_DISABLED)
    for cw, state in (
        (0x06, S.READY_TO_SWITCH_ON),
        (0x07, S.SWITCHED_ON),
        (0x0F, S.OPERATION_ENABLED),
    ):
        d.controlword(cw)
        assert d.state is state
    assert d.enabled


@pytest.mark.parametrize(("start", "command"), sorted(TRANSITIONS, key=str))
def test_every_table_entry_is_followed(start: State, command: Command) -> None:
    d = DriveStateMachine(start)
    d.previous_controlword = 0
    d.controlword(CONTROLWORD[command])
    assert d.state is TRANSITIONS[start, command]


def test_a_command_the_table_does_not_have_leaves_the_state() -> None:
    d = DriveStateMachine(S.SWITCH_ON_DISABLED)
    d.controlword(0x0F)  # enable operation straight from switch on disabled: not allowed
    assert d.state is S.SWITCH_ON_DISABLED
    d = DriveStateMachine(S.QUICK_STOP_ACTIVE)
    d.controlword(0x0F)  # no transition 16 with quick-stop option code 2
    assert d.state is S.QUICK_STOP_ACTIVE


@pytest.mark.parametrize("state", [s for s in State if s not in (S.FAULT, S.FAULT_REACTION_ACTIVE)])
def test_a_fault_in_any_state_starts_the_fault_reaction(state: State) -> None:
    d = DriveStateMachine(state)
    assert d.event(Event.FAULT)
    assert d.state is S.FAULT_REACTION_ACTIVE and d.ramping
    assert d.event(Event.FAULT_REACTION_COMPLETE)
    assert d.state is S.FAULT
    assert not d.event(Event.FAULT)  # a further fault keeps it in fault


def test_fault_reset_is_the_rising_edge_of_bit_7() -> None:
    d = DriveStateMachine(S.FAULT)
    d.controlword(0x80)
    assert d.state is S.SWITCH_ON_DISABLED
    d = DriveStateMachine(S.FAULT)
    d.previous_controlword = 0x80  # bit 7 already high in the frame before: no edge
    d.controlword(0x80)
    assert d.state is S.FAULT
    d.controlword(0x00)
    d.controlword(0x80)
    assert d.state is S.SWITCH_ON_DISABLED


def test_quick_stop_ends_in_switch_on_disabled() -> None:
    d = DriveStateMachine(S.OPERATION_ENABLED)
    d.controlword(0x02)
    assert d.state is S.QUICK_STOP_ACTIVE and d.state in RAMP_STATES
    assert not d.event(Event.FAULT_REACTION_COMPLETE)  # not the quick stop's event
    assert d.event(Event.QUICK_STOP_COMPLETE)
    assert d.state is S.SWITCH_ON_DISABLED


def test_abort_connection_quick_stop_only_from_operation_enabled() -> None:
    d = DriveStateMachine(S.SWITCHED_ON)
    assert not d.event(Event.ABORT_QUICK_STOP)
    d = DriveStateMachine(S.OPERATION_ENABLED)
    assert d.event(Event.ABORT_QUICK_STOP)
    assert d.state is S.QUICK_STOP_ACTIVE
