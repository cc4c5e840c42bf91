"""The six drives' CiA 402 side of one control period: what each drive does with its command,
its watchdogs and stroke check, and the physics its state asks of its leg (force applied,
brake, stopping ramp). :class:`plant_emulator.node.EmulatorNode` owns the bus (SYNC, NMT,
frames out) and calls these in the order its module doc gives; the EMCY a drive raises goes
out through the node's ``emcy(i, code, register, reason)``.

Per-leg state is kept in plain lists indexed by the leg's position in ``legs`` (the period's
loops index them; no per-leg objects on the hot path).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from hil.protocol.cia402 import EmcyCode, EmcyReason, ErrorRegister, State
from plant_emulator.brake import LegConstraints, LegMode
from plant_emulator.drive_state import RAMP_COMPLETE, RAMP_STATES, DriveStateMachine, Event

MODE_CST = 10
"""CiA 402 mode 'cyclic synchronous torque/force'."""

Emcy = Callable[[int, int, int, int], None]  # (leg index, code, register, reason)

_COMM_REGISTER = int(ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION)
_PROFILE_REGISTER = int(ErrorRegister.GENERIC | ErrorRegister.PROFILE)
# the two RAMP_STATES, which physics() tests by identity (no hashing)
_QUICK_STOP, _FAULT_REACTION = State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE


class DriveBank:
    """The CiA 402 state machines of ``n`` drives and what each period does with them.

    ``release_periods``: periods the brake stays engaged after entering operation enabled;
    ``command_timeout`` / ``sync_timeout``: the watchdogs' periods; ``abort_quick_stop``: a
    command timeout quick-stops instead of faulting; ``stroke``: (min, max) leg length.
    """

    def __init__(
        self,
        n: int,
        *,
        auto_enable: bool,
        release_periods: int,
        command_timeout: int,
        sync_timeout: int,
        abort_quick_stop: bool,
        stroke: tuple[float, float],
    ) -> None:
        self.release_periods = release_periods
        self.command_timeout = command_timeout
        self.sync_timeout = sync_timeout
        self.abort_quick_stop = abort_quick_stop
        self.stroke = stroke
        start = State.OPERATION_ENABLED if auto_enable else State.NOT_READY_TO_SWITCH_ON
        self.drives = [DriveStateMachine(start) for _ in range(n)]
        self.mode = [MODE_CST if auto_enable else 0] * n
        self.enabled = [auto_enable] * n  # in operation enabled at the last period
        self.release_left = [0] * n
        self.ramp_ran = [False] * n  # the last period ran (or skipped) the stopping ramp
        self.missed = [0] * n  # consecutive SYNCs without a command
        self.warning = [False] * n
        self.applied = np.zeros(n)  # the last commanded force of each leg
        self.force_cmd = np.zeros(n)  # the force each leg gets this period

    def complete_ramps(self, constraints: LegConstraints) -> None:
        """Stopping ramps that ended during the last period: quick stop active -> switch on
        disabled, fault reaction active -> fault."""
        ramp_ran = self.ramp_ran
        for i, d in enumerate(self.drives):
            if ramp_ran[i] and d.state in RAMP_STATES and constraints.mode(i) is LegMode.BRAKED:
                d.event(RAMP_COMPLETE[d.state])

    def no_sync(self) -> None:
        """A period without SYNC: no command is missing, no warning is reported."""
        self.warning = [False] * len(self.drives)

    def commands(
        self,
        legs: tuple[int, ...],
        pending: dict[int, tuple[float, int, int]],
        *,
        synced: bool,
        missing: Counter[int],
        emcy: Emcy,
    ) -> None:
        """Each drive's command received since the last SYNC (``pending``, by leg, cleared):
        its controlword to the state machine, its force and mode kept; a drive without one
        holds and counts the miss (after the first SYNC), and reports it in the warning bit."""
        drives, warning, missed = self.drives, self.warning, self.missed
        for i, leg in enumerate(legs):
            d = drives[i]
            cmd = pending.get(leg)
            if cmd is None:
                warning[i] = synced
                if synced:
                    missing[leg] += 1
                    missed[i] += 1
                continue
            warning[i] = False
            missed[i] = 0
            force, controlword, mode = cmd
            self.applied[i] = force
            self.mode[i] = mode
            was = d.state
            d.controlword(controlword)
            if was is State.FAULT and d.state is State.SWITCH_ON_DISABLED:
                emcy(i, EmcyCode.NO_ERROR, 0, EmcyReason.NONE)  # error reset
        pending.clear()

    def watchdogs(self, sync: bool, missed_syncs: int, lengths: list[float], emcy: Emcy) -> None:
        """In operation enabled: the command watchdog, the SYNC watchdog, the stroke."""
        lo, hi = self.stroke
        missed = self.missed
        for i, d in enumerate(self.drives):
            if d.state is not State.OPERATION_ENABLED:
                continue
            if sync and missed[i] >= self.command_timeout:
                d.event(Event.ABORT_QUICK_STOP if self.abort_quick_stop else Event.FAULT)
                emcy(i, EmcyCode.RPDO_TIMEOUT, _COMM_REGISTER, EmcyReason.COMMAND_TIMEOUT)
            elif missed_syncs >= self.sync_timeout:
                d.event(Event.FAULT)
                emcy(i, EmcyCode.COMMUNICATION, _COMM_REGISTER, EmcyReason.SYNC_TIMEOUT)
            elif not lo <= lengths[i] <= hi:
                d.event(Event.FAULT)
                emcy(i, EmcyCode.REFERENCE_LIMIT, _PROFILE_REGISTER, EmcyReason.STROKE_LIMIT)

    def physics(
        self, lengths: list[float], rates: list[float], constraints: LegConstraints
    ) -> None:
        """Force command and brake / ramp of each leg for the state it is in (the table in
        :mod:`plant_emulator.drive_state`); the forces are left in :attr:`force_cmd`."""
        force = self.force_cmd
        enabled, release_left, ramp_ran = self.enabled, self.release_left, self.ramp_ran
        mode, applied = self.mode, self.applied
        for i, d in enumerate(self.drives):
            state = d.state
            if state is State.OPERATION_ENABLED:
                if not enabled[i]:
                    enabled[i] = True
                    release_left[i] = self.release_periods
                if mode[i] == MODE_CST:
                    force[i] = applied[i]
                    if release_left[i] > 0:
                        release_left[i] -= 1
                        constraints.engage(i, lengths[i])
                    elif constraints.active and constraints.mode(i) is not LegMode.FREE:
                        constraints.release(i)
                else:  # not a force mode: no force, brake on, released again only after CST
                    force[i] = 0.0
                    release_left[i] = self.release_periods
                    constraints.engage(i, lengths[i])
                continue
            enabled[i] = False
            force[i] = 0.0
            ramp = state is _QUICK_STOP or state is _FAULT_REACTION
            ramp_ran[i] = ramp  # reported for one SYNC at least, then completed
            if ramp:
                constraints.start_ramp(i, rates[i])  # no-op if braked or ramping
            else:
                constraints.engage(i, lengths[i])
