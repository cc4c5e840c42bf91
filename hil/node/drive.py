"""One leg's drive as the controller node sees it: its CiA 402 state, the enable handshake and
its EMCY (the master side of canopen's ``BaseNode402``).

The drive's state comes from the statusword of its cyclic feedback (alive-counted,
CRC-checked every period). The enable handshake is CiA 402's table
(:data:`hil.protocol.cia402.ENABLE_SEQUENCE`: shutdown -> switch on -> enable operation) with
one rule of this node: *enable operation* goes to a drive only once every drive the node
commands is switched on, so all reach operation enabled at the same SYNC. An EMCY is
diagnosis, never the trigger of a reaction: its text is added to the reason of the trip the
statusword causes (a forged EMCY that happened to pass its CRC is recorded, never acted on).

A node keeps one :class:`Drive` per leg of the platform: the legs it commands (each linked to
its :class:`hil.node.routing.LegPort`) and the others, whose feedback it watches (a drive that
leaves operation enabled anywhere stops every controller process; the master ends the run
only when every drive is braked).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from hil.protocol.cia402 import (
    CONTROLWORD,
    ENABLE_SEQUENCE,
    Command,
    EmcyCode,
    State,
    state_from_statusword,
)

MODE_CST = 10  # CiA 402 cyclic synchronous torque (force) mode
BRAKED = frozenset({State.SWITCH_ON_DISABLED, State.FAULT, State.NOT_READY_TO_SWITCH_ON})
"""States in which a drive has engaged its holding brake (the end of a stop)."""
FAULTED = frozenset({State.FAULT, State.FAULT_REACTION_ACTIVE})
_READY = frozenset({State.SWITCHED_ON, State.OPERATION_ENABLED})
# The statusword's low byte decides the state (hil.protocol.cia402): its 256 values, looked up
# in one step on the 1 kHz path.
_STATES: tuple[State | None, ...] = tuple(state_from_statusword(b) for b in range(256))
_ENABLE = CONTROLWORD[Command.ENABLE_OPERATION]
_SWITCH_ON = CONTROLWORD[Command.SWITCH_ON]
_WAIT = CONTROLWORD[Command.DISABLE_VOLTAGE]  # fault, quick stop, not ready: wait
_NEXT: dict[State, int] = {state: CONTROLWORD[cmd] for state, cmd in ENABLE_SEQUENCE.items()}


class Drive:
    """The state a drive's statusword last reported, and the text of its last EMCY."""

    __slots__ = ("emcy", "leg", "state")

    def __init__(self, leg: int) -> None:
        self.leg = leg
        self.state: State | None = None  # no feedback yet
        self.emcy: str | None = None  # the last EMCY's description (None: none, or reset)

    def status(self, statusword: int) -> State | None:
        """Interpret a statusword (``None``: a combination CiA 402 does not define)."""
        state = self.state = _STATES[int(statusword) & 0xFF]
        return state

    @property
    def label(self) -> str:
        return self.state.label if self.state is not None else "no feedback"

    def handshake_controlword(self, all_ready: bool) -> int:
        """The next controlword of the enable handshake; ``all_ready``: every drive of the
        node is switched on (or operation enabled), so enable operation may go to all."""
        state = self.state
        if state in _READY:
            return _ENABLE if all_ready else _SWITCH_ON  # one not ready: the others wait
        if state is not None and state in _NEXT:
            return _NEXT[state]
        return _WAIT

    def on_emcy(self, values: Mapping[str, int]) -> None:
        """An EMCY of this drive (``error_code``, ``error_register``, ``reason``): its text is
        kept for the reason of a trip; code 0 (error reset) clears it."""
        code = values["error_code"]
        if code == EmcyCode.NO_ERROR:
            self.emcy = None
            return
        try:
            label = EmcyCode(code).name.lower().replace("_", " ")
        except ValueError:
            label = "unknown code"
        self.emcy = (
            f"EMCY 0x{code:04X} ({label}), error register 0x{values['error_register']:02X}, "
            f"reason {values['reason']}"
        )

    def explain(self, what: str) -> str:
        """``what`` went wrong with this drive, with its last EMCY's text if it sent one."""
        return what + (f" ({self.emcy})" if self.emcy else "")


def all_ready(drives: Iterable[Drive]) -> bool:
    """Every drive switched on or operation enabled: enable operation may go to all at once."""
    return all(d.state in _READY for d in drives)


def all_braked(drives: Iterable[Drive]) -> bool:
    return all(d.state in BRAKED for d in drives)
