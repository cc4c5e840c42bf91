"""The controller node's view of one drive (hil.node.drive): statusword interpretation, the
enable handshake against CiA 402's transition table, the EMCY text."""

from __future__ import annotations

import pytest

from hil.node.drive import BRAKED, Drive, all_braked, all_ready
from hil.protocol.cia402 import (
    CONTROLWORD,
    Command,
    EmcyCode,
    State,
    command_from_controlword,
    next_state,
    state_from_statusword,
    statusword,
)


def test_the_state_is_the_statusword_as_cia402_reads_it() -> None:
    """Every 16-bit statusword (the high byte carries manufacturer bits the masks ignore)."""
    drive = Drive(1)
    for sw in range(0x10000):
        assert drive.status(sw) is state_from_statusword(sw), hex(sw)
        assert drive.state is state_from_statusword(sw)


def _step(drives: list[Drive], states: list[State], lag: dict[int, int], k: int) -> list[int]:
    """One SYNC: each drive reports its state, the node answers each with its controlword,
    each drive follows CiA 402's table (a drive in ``lag`` ignores commands until cycle
    ``lag[i]``)."""
    for d, s in zip(drives, states, strict=True):
        d.status(statusword(s))
    ready = all_ready(drives)
    words = [d.handshake_controlword(ready) for d in drives]
    for i, cw in enumerate(words):
        if k >= lag.get(i, 0):
            states[i] = next_state(states[i], command_from_controlword(cw))
    return words


def test_the_handshake_enables_every_drive_at_the_same_sync() -> None:
    """Three drives from switch on disabled, one of them two cycles slow: the others wait
    switched on, so all reach operation enabled together."""
    drives = [Drive(leg) for leg in (1, 2, 3)]
    states = [State.SWITCH_ON_DISABLED] * 3
    lag = {2: 2}  # drive 3 answers from cycle 2 on
    history = []
    for k in range(8):
        words = _step(drives, states, lag, k)
        history.append((words, list(states)))
        if all(s is State.OPERATION_ENABLED for s in states):
            break
    first = [w for w, _ in history]
    shutdown, switch_on, enable = (
        CONTROLWORD[Command.SHUTDOWN],
        CONTROLWORD[Command.SWITCH_ON],
        CONTROLWORD[Command.ENABLE_OPERATION],
    )
    assert first[0] == [shutdown] * 3
    assert first[1] == [switch_on, switch_on, shutdown]  # drive 3 still disabled
    # drives 1 and 2 are switched on; drive 3 is not ready: no enable operation yet
    assert first[2] == [switch_on, switch_on, shutdown]
    assert first[3] == [switch_on, switch_on, switch_on]
    assert first[4] == [enable] * 3  # every drive switched on: enable all at once
    enabled_at = [
        next(k for k, (_, st) in enumerate(history) if st[i] is State.OPERATION_ENABLED)
        for i in range(3)
    ]
    assert enabled_at == [4, 4, 4]


@pytest.mark.parametrize(
    "state",
    [
        None,
        State.FAULT,
        State.FAULT_REACTION_ACTIVE,
        State.QUICK_STOP_ACTIVE,
        State.NOT_READY_TO_SWITCH_ON,
    ],
)
def test_a_drive_that_cannot_be_enabled_gets_disable_voltage(state: State | None) -> None:
    drive = Drive(4)
    drive.state = state
    assert drive.handshake_controlword(True) == CONTROLWORD[Command.DISABLE_VOLTAGE]


def test_braked_and_ready_sets() -> None:
    drives = [Drive(1), Drive(2)]
    assert not all_braked(drives)  # no feedback yet: not known to be braked
    drives[0].state, drives[1].state = State.SWITCH_ON_DISABLED, State.FAULT
    assert all_braked(drives) and State.OPERATION_ENABLED not in BRAKED
    drives[1].state = State.SWITCHED_ON
    assert not all_braked(drives) and not all_ready(drives)
    drives[0].state = State.OPERATION_ENABLED
    assert all_ready(drives)


def test_the_emcy_text_is_kept_until_an_error_reset() -> None:
    drive = Drive(3)
    assert drive.explain("drive left operation enabled") == "drive left operation enabled"
    drive.on_emcy({"error_code": EmcyCode.OVER_CURRENT, "error_register": 0x03, "reason": 3})
    assert drive.explain("x") == ("x (EMCY 0x2310 (over current), error register 0x03, reason 3)")
    drive.on_emcy({"error_code": 0x1234, "error_register": 0x01, "reason": 0})
    assert "EMCY 0x1234 (unknown code)" in drive.explain("x")
    drive.on_emcy({"error_code": EmcyCode.NO_ERROR, "error_register": 0, "reason": 0})
    assert drive.explain("x") == "x"
