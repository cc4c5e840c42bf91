"""The emulator node: six CiA 402 leg drives on a CAN bus around a :class:`DrivenPlant`.

Cycle (CiA 402 cyclic synchronous force mode). On SYNC k each drive

1. runs the ``on_cycle(k, node)`` hook (scheduled events: payload change, injected fault),
2. completes a stopping ramp that ended during the last period (quick stop active -> switch on
   disabled, fault reaction active -> fault),
3. processes the controlword of the command it received after SYNC k-1 (the controlword of
   the frame before is the ``previous`` of the fault-reset edge); a drive that got none keeps
   its state and its previous force (zero-order hold), the miss is counted and reported in the
   statusword's warning bit,
4. checks its watchdogs and its stroke (in operation enabled only, see below),
5. sets its leg's physics for the state (table in :mod:`plant_emulator.drive_state`): force
   applied only in operation enabled with mode 10 (CST) once the brake-release time has passed;
   in operation enabled with any other mode the force is 0 and the brake stays engaged;
   brake engaged in every other state; the stopping ramp in quick stop / fault reaction,
6. samples its leg and sends its feedback frame (position, velocity, statusword) for cycle k,
7. then the plant advances one control period (lock-step).

So a command sent in reply to SYNC k acts from SYNC k+1 on: 0x06 after SYNC 0 reports
"ready to switch on" at SYNC 1, 0x07 "switched on" at SYNC 2, 0x0F "operation enabled" at SYNC 3.

Watchdogs (CiA 402 0x6007 "abort connection" style), in operation enabled:

* ``drive.command_timeout_periods`` consecutive SYNCs without a valid command -> fault reaction
  (or quick stop with ``drive.abort_connection = "quick_stop"``), EMCY 0x8250 (RPDO timeout),
  error register generic | communication, reason 1;
* ``drive.sync_timeout_periods`` consecutive periods without SYNC -> fault reaction, EMCY
  0x8100, reason 2. A period without SYNC is seen two ways: a SYNC whose cycle counter jumps
  by more than 1 (CiA 301's counter 1..240, unwrapped against the plant's period by
  :func:`hil.protocol.sync.unwrap`: up to 120 ahead is a loss; the node first integrates each
  missing period with the state machine it would have had, then handles the SYNC), or
  :meth:`EmulatorNode.idle_period`, which a wall-clock supervisor calls when a period passed
  without SYNC. ``on_cycle`` is not called for a period without SYNC;
* a leg outside ``[stroke_min_m, stroke_max_m]`` -> fault reaction, EMCY 0x8612, reason 4.

An EMCY goes out when the drive detects the event; its cycle field is that period (mod 256).
A fault reset (rising bit 7 in fault) sends an EMCY with error code 0 and error register 0.

NMT: the first 'start remote node' completes the drives' boot (not ready to switch on ->
switch on disabled) and is answered with one 'operational' heartbeat per drive; 'stop remote
node' (0x02, node 0 or one of the legs) disables every drive (brake engaged, a faulted drive
stays in fault), sends one 'stopped' heartbeat per drive and sets :attr:`stopped`: from then on
the node answers no SYNC. The drives answer SYNC before the NMT start too (reporting "not
ready to switch on"). :meth:`kill` makes the node a dead process: it ignores every frame and
sends nothing.

Bookkeeping: ``decoder.rejections`` counts frames the decoder refused per reason;
``rejections_other`` counts frames refused before or after decoding by the node itself:
``"not_subscribed"`` (an identifier the node does not listen to: a kernel filter would have
dropped it) and ``"stopped"`` (a SYNC or command after the NMT stop).

Nothing here reads a clock or draws an unseeded random number: the plant advances exactly one
period per SYNC (or per missing period), which makes lock-step runs bit-identical. The node
owns no bus lifecycle: the caller creates the bus and closes it.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from hil.bounded_log import BoundedLog
from hil.errors import EncodeError
from hil.platform.errors import StateError
from hil.protocol.cia402 import EmcyCode, EmcyReason, ErrorRegister, State, statusword
from hil.protocol.codec import COMMAND, NMT, SYNC, SYNC_FD, UNIT, Decoded, Protocol
from hil.protocol.layout import COUNTER_SIGNAL
from hil.protocol.sync import first_cycle, unwrap
from plant_emulator.drive import DrivenPlant, FloatArray
from plant_emulator.drive_bank import DriveBank
from plant_emulator.drive_state import Event

NMT_START = 0x01
"""CANopen NMT command 'start remote node'."""
NMT_STOP = 0x02
"""CANopen NMT command 'stop remote node'."""
NMT_OPERATIONAL = 0x05
"""CANopen heartbeat state 'operational'."""
NMT_STOPPED = 0x04
"""CANopen heartbeat state 'stopped'."""

TruthHook = Callable[[int, float, np.ndarray, np.ndarray], None]
FeedbackFilter = Callable[[int, FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
CycleHook = Callable[[int, "EmulatorNode"], None]

_INJECTED_REGISTER: dict[int, int] = {
    EmcyCode.OVER_CURRENT: ErrorRegister.GENERIC | ErrorRegister.CURRENT,
    EmcyCode.DRIVE_TEMPERATURE: ErrorRegister.GENERIC | ErrorRegister.TEMPERATURE,
}
_COMM_REGISTER = int(ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION)
_STATUSWORD = {(s, w): statusword(s, warning=w) for s in State for w in (False, True)}
# the same by member name: a str key hashes in C, an Enum member's __hash__ is Python code
_STATUSWORD_BY_NAME = {s.name: (_STATUSWORD[s, False], _STATUSWORD[s, True]) for s in State}
_COMMAND_ORDER = ("force_n", "controlword", "mode", COUNTER_SIGNAL)  # the commands' hot path


def brake_release_periods(brake_release_s: float, period_s: float) -> int:
    """Whole control periods the brake stays engaged after entering operation enabled (>= 1)."""
    return max(1, math.ceil(brake_release_s / period_s - 1e-9))


class EmulatorNode:
    """Six emulated CiA 402 drives answering SYNC with feedback and applying force commands.

    ``auto_enable=True`` starts every drive in operation enabled (mode CST, brake released):
    the behaviour before the drives had a state machine, for masters without the enable
    handshake. The watchdogs are armed in that mode too.

    ``defer_advance`` (the realtime loop): the plant's integration over a period runs after the
    SYNC's feedback is out, when the loop calls :meth:`advance_pending` (or at the next period
    at the latest), so that it does not hold the GIL while the controller of the same process
    computes. The drives' CiA 402 side of each period is :class:`DriveBank`
    (:mod:`plant_emulator.drive_bank`).
    """

    def __init__(
        self,
        driven: DrivenPlant,
        bus: can.BusABC,
        protocol: Protocol,
        *,
        fd: bool,
        period_s: float,
        legs: tuple[int, ...] = (1, 2, 3, 4, 5, 6),
        on_truth: TruthHook | None = None,
        heartbeat_due: Callable[[int, int], bool] | None = None,
        feedback_filter: FeedbackFilter | None = None,
        on_cycle: CycleHook | None = None,
        auto_enable: bool = False,
        defer_advance: bool = False,
    ) -> None:
        self.driven = driven
        self.defer_advance = defer_advance  # (class doc)
        self.advance_due = False
        self.bus = bus
        self.protocol = protocol
        self.decoder = protocol.decoder()
        self.fd = fd
        self.period_s = period_s
        self.legs = legs
        self.on_truth = on_truth
        self.heartbeat_due = heartbeat_due  # (leg, cycle) -> send the heartbeat now
        self.feedback_filter = feedback_filter
        self.on_cycle = on_cycle
        self._sync_id = protocol.message(SYNC_FD if fd else SYNC).frame_id
        self._nmt_id = protocol.message(NMT).frame_id
        self._cmd_ids, self._cmd_hot = _command_tables(protocol, self.decoder, fd, legs)
        self._pending: dict[int, tuple[float, int, int]] = {}  # leg -> (force, cw, mode)
        self.bank = _drive_bank(driven, len(legs), period_s, auto_enable=auto_enable)
        self._drives = self.bank.drives
        self._emcy_counter = [0] * len(legs)
        self._init_period_state()
        self._init_counts()
        if not auto_enable:  # every brake engaged where its leg is
            lengths = driven.plant.leg_lengths
            for i in range(len(legs)):
                driven.constraints.engage(i, float(lengths[i]))

    def _init_period_state(self) -> None:
        self.cycle = -1  # (unwrapped) cycle of the last SYNC handled
        self.sim_time_s = 0.0
        self.started = False
        self.stopped = False
        self.killed = False
        self._missed_syncs = 0  # consecutive periods without SYNC
        self._next_period: int | None = None  # period the plant is at (unwrapped)
        self._now = 0  # period being processed (or the last one processed)
        self._synced = False
        self._fresh = True

    def _init_counts(self) -> None:
        self.missing_commands: Counter[int] = Counter()
        self.rejected: BoundedLog[str] = BoundedLog()  # details; ``rejected.total`` counts
        self.rejections_other: Counter[str] = Counter()
        self.frames_sent = 0
        self.encode_errors: BoundedLog[str] = BoundedLog()
        self.emcy_sent: BoundedLog[tuple[int, int, int]] = BoundedLog()  # (period, leg, code)

    # --- read-only state -----------------------------------------------------------------
    def drive_states(self) -> tuple[State, ...]:
        """CiA 402 state of each drive (in ``legs`` order)."""
        return tuple(d.state for d in self._drives)

    def brake_engaged(self) -> tuple[bool, ...]:
        """Whether each leg's holding brake is engaged now."""
        return self.driven.constraints.braked()

    @property
    def period(self) -> int:
        """The period the plant is at: the next SYNC is expected for it (unwrapped)."""
        return 0 if self._next_period is None else self._next_period

    def can_filters(self) -> list[dict[str, int]]:
        """Kernel receive filters: NMT, the SYNC and the legs' command frames only."""
        ids = [self._nmt_id, self._sync_id, *self._cmd_ids]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    # --- frames in -------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """React to one received frame (never raises for a bad frame: it is counted)."""
        if self.killed:
            return
        frame_id = msg.arbitration_id
        if frame_id == self._nmt_id:
            self._on_nmt(msg)
            return
        if frame_id != self._sync_id and frame_id not in self._cmd_ids:
            self.rejections_other["not_subscribed"] += 1  # a filter would have dropped it
            return
        if self.stopped:
            self.rejections_other["stopped"] += 1
            return
        hot = self._cmd_hot.get(frame_id)
        if hot is not None and (got := hot[1](msg)) is not None:
            self._pending[hot[0]] = (float(got[0]), int(got[1]), int(got[2]))
            return
        result = self.decoder.decode(msg)
        if not isinstance(result, Decoded):
            self.rejected.append(str(result))
            return
        values = result.values
        if frame_id == self._sync_id:
            self._on_sync(int(values["cycle_counter"]))  # 1..240 (range-checked by the decoder)
        else:
            self._pending[self._cmd_ids[frame_id]] = (
                float(values["force_n"]),
                int(values["controlword"]),
                int(values["mode"]),
            )

    def _on_nmt(self, msg: can.Message) -> None:
        result = self.decoder.decode(msg)
        if not isinstance(result, Decoded):
            self.rejected.append(str(result))
            return
        command = result.values["command"]
        if result.values["node_id"] not in (0, *self.legs):
            return
        if command == NMT_START and not self.started and not self.stopped:
            self.started = True
            for d in self._drives:
                d.event(Event.BOOT_COMPLETE)
            self._heartbeats(NMT_OPERATIONAL, self.sim_time_s)
        elif command == NMT_STOP and not self.stopped:
            self.advance_pending()
            self.stopped = True
            lengths = self.driven.plant.leg_lengths
            for i, d in enumerate(self._drives):
                if d.state is not State.FAULT:
                    d.state = State.SWITCH_ON_DISABLED  # disabled by the NMT stop
                self.driven.constraints.release(i)  # a ramp in progress ends: brake now
                self.driven.constraints.engage(i, float(lengths[i]))
            self.bank.force_cmd[:] = 0.0
            self.driven.command(self.bank.force_cmd)
            self._heartbeats(NMT_STOPPED, self.sim_time_s)

    def _on_sync(self, counter: int) -> None:
        """A SYNC with CiA 301 counter ``counter`` (1..240): its cycle is unwrapped against the
        period the plant is at (which idle periods advance too), by counting wraps
        (:func:`hil.protocol.sync.unwrap`). A later SYNC first integrates each missing period;
        a repeat or an older one (not a new cycle) is handled at the current period."""
        if self._next_period is None:
            cycle = first_cycle(counter)  # the first SYNC heard: the counter's first turn
            self._next_period = cycle
        else:
            cycle = unwrap(counter, self._next_period - 1)
            for _ in range(cycle - self._next_period):  # SYNCs lost (none for an old SYNC)
                self._run_period(None)
        self.cycle = cycle
        self._run_period(cycle)

    # --- supervisor and fault-injection hooks ----------------------------------------------
    def idle_period(self) -> None:
        """One period passed without SYNC (called by a wall-clock supervisor): advance the
        plant one period, count the missing SYNC, send heartbeats / EMCY as due."""
        if self.killed or self.stopped:
            return
        if self._next_period is None:
            self._next_period = 0
        self._run_period(None)

    def inject_drive_fault(self, leg: int, code: EmcyCode) -> None:
        """Put drive ``leg`` into fault reaction active with an EMCY (reason 3)."""
        if leg not in self.legs:
            raise StateError(f"inject_drive_fault: leg {leg!r} is not one of {self.legs}")
        if self.killed or self.stopped:  # a dead or NMT-stopped node sends no EMCY
            return
        i = self.legs.index(leg)
        register = _INJECTED_REGISTER.get(
            int(code), ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER
        )
        self._drives[i].event(Event.FAULT)
        self._emcy(i, int(code), int(register), EmcyReason.INJECTED_FAULT)

    def kill(self) -> None:
        """From now on ignore every frame and send nothing (a killed process)."""
        self.killed = True

    # --- one period --------------------------------------------------------------------------
    def _run_period(self, cycle: int | None) -> None:
        """One control period; ``cycle`` is the SYNC's counter, ``None`` if no SYNC came."""
        self.advance_pending()  # a deferred integration not done before this period
        period = self.period
        self._now = period
        self.sim_time_s = period * self.period_s
        sync = cycle is not None
        if sync and self.on_cycle is not None:
            self.on_cycle(cycle, self)  # type: ignore[arg-type]
        bank = self.bank
        constraints = self.driven.constraints
        bank.complete_ramps(constraints)  # stopping ramps that ended during the last period
        if sync:
            self._missed_syncs = 0
            bank.commands(
                self.legs,
                self._pending,
                synced=self._synced,
                missing=self.missing_commands,
                emcy=self._emcy,
            )
        else:
            self._missed_syncs += 1
            bank.no_sync()
        # read-only views of the plant's leg state, valid until the advance below
        lengths, rates = self.driven.plant.leg_state()
        if self._fresh:  # the brakes engaged at construction grip where the legs are now
            self._fresh = False
            braked = np.array(constraints.braked(), dtype=bool)
            constraints.lock_length_m[braked] = lengths[braked]
        lengths_m = lengths.tolist()  # Python floats: the per-leg code below indexes them
        bank.watchdogs(sync, self._missed_syncs, lengths_m, self._emcy)
        bank.physics(lengths_m, rates.tolist(), constraints)
        self.driven.hold(bank.force_cmd)
        if sync:
            self._feedback(cycle, lengths, rates)  # type: ignore[arg-type]
        if self.heartbeat_due is not None:
            beat = cycle if sync else period
            for leg in self.legs:
                if self.heartbeat_due(leg, beat):  # type: ignore[arg-type]
                    self._heartbeat(leg, NMT_OPERATIONAL, self.sim_time_s)
        self._synced = self._synced or sync
        self._next_period = period + 1
        if self.defer_advance and sync:
            self.advance_due = True  # the loop calls advance_pending() in the period's slack
        else:
            self.driven.advance(self.period_s)

    def advance_pending(self) -> bool:
        """Integrate the plant over the period of the last SYNC, if not done yet (with
        ``defer_advance``); True if it ran. The period's forces were fixed at the SYNC (a
        command received after it acts from the next SYNC on), so when within the period the
        integration runs does not change the physics."""
        if not self.advance_due:
            return False
        self.advance_due = False
        self.driven.advance(self.period_s)
        return True

    def commands_in(self) -> bool:
        """Every leg's command for the next SYNC has arrived."""
        return len(self._pending) == len(self.legs)

    def _feedback(self, cycle: int, lengths: FloatArray, rates: FloatArray) -> None:
        plant = self.driven.plant
        if self.on_truth is not None:
            self.on_truth(cycle, self.sim_time_s, plant.pose, self.driven.drives.force_n.copy())
        pos, vel = self.driven.drives.measure_into(lengths, rates)
        if self.feedback_filter is not None:
            pos, vel = self.feedback_filter(cycle, pos, vel)
        positions, velocities = pos.tolist(), vel.tolist()
        counter = cycle % 16
        encode, fd, drives, warning = (
            self.protocol.encode_feedback,
            self.fd,
            self._drives,
            self.bank.warning,
        )
        for i, leg in enumerate(self.legs):
            try:
                msg = encode(
                    leg,
                    position_m=positions[i],
                    velocity_m_s=velocities[i],
                    status=_STATUSWORD_BY_NAME[drives[i].state._name_][warning[i]],
                    counter=counter,
                    fd=fd,
                )
            except EncodeError as exc:  # leg beyond what the wire carries: counted, not sent
                self.encode_errors.append(f"cycle {cycle}: {exc}")
                continue
            self._send(msg, self.sim_time_s)

    # --- frames out -------------------------------------------------------------------------
    def _send(self, msg: can.Message, timestamp: float) -> None:
        msg.timestamp = timestamp
        self.bus.send(msg)
        self.frames_sent += 1

    def _heartbeat(self, leg: int, state: int, timestamp: float) -> None:
        self._send(self.protocol.encode_heartbeat(leg, state=state), timestamp)

    def _heartbeats(self, state: int, timestamp: float) -> None:
        for leg in self.legs:
            self._heartbeat(leg, state, timestamp)

    def _emcy(self, i: int, code: int, register: int, reason: int) -> None:
        leg = self.legs[i]
        period = self._now
        msg = self.protocol.encode_emcy(
            leg,
            error_code=int(code),
            error_register=register,
            drive_status=statusword(self._drives[i].state, warning=self.bank.warning[i]),
            reason=int(reason),
            cycle=period,
            counter=self._emcy_counter[i],
        )
        self._emcy_counter[i] = (self._emcy_counter[i] + 1) % 16
        self.emcy_sent.append((period, leg, int(code)))
        self._send(msg, period * self.period_s)


def _drive_bank(driven: DrivenPlant, n: int, period_s: float, *, auto_enable: bool) -> DriveBank:
    """The drives' CiA 402 side, with the drive parameters and the stroke of ``driven``."""
    dp = driven.drives.params
    return DriveBank(
        n,
        auto_enable=auto_enable,
        release_periods=brake_release_periods(dp.brake_release_s, period_s),
        command_timeout=dp.command_timeout_periods,
        sync_timeout=dp.sync_timeout_periods,
        abort_quick_stop=dp.abort_connection == "quick_stop",
        stroke=(driven.plant.params.stroke_min_m, driven.plant.params.stroke_max_m),
    )


def _command_tables(
    protocol: Protocol, decoder: Any, fd: bool, legs: tuple[int, ...]
) -> tuple[dict[int, int], dict[int, tuple[int, Any]]]:
    """The legs' command identifiers (-> leg), and for E2E ones the codec's compiled receiver
    (a good command with the next alive counter, counted as ``decode()`` would; any other
    frame goes through ``decode()``)."""
    pattern = UNIT if fd else COMMAND
    commands = [protocol.message(pattern.format(leg=leg)) for leg in legs]
    ids = {layout.frame_id: leg for layout, leg in zip(commands, legs, strict=True)}
    hot = {
        layout.frame_id: (leg, decoder.receiver(layout.name, _COMMAND_ORDER))
        for layout, leg in zip(commands, legs, strict=True)
        if layout.is_e2e
    }
    return ids, hot
