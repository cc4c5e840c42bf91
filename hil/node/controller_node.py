"""The controller node: some (or all) of the six leg units, and optionally the SYNC master.

Per cycle k, as the bus carries it (the schedule of the profile):

* **classical** profile: SYNC k -> FEEDBACK_i -> leg unit i publishes EXCHANGE_i (its
  ``c_i dq_i`` and derivative, eq. 9) -> once both neighbours' EXCHANGE of cycle k are in,
  COMMAND_i (the force of eq. 18);
* **fd** profile: SYNC_FD k -> FEEDBACK_FD_i -> leg unit i sends one UNIT_i frame carrying its
  force and its exchange values; the force uses the neighbours' exchange of cycle k-1 (the
  UNIT frames of the previous cycle): merging the two frames is what fits 1 kHz in 70 % of a
  1/5 Mbit/s CAN FD bus (see README "Bus load"), at the price of one period of delay on the
  neighbours' terms.

Every leg unit sees only its own drive's feedback and its neighbours' exchange *as decoded
from the bus*: a :class:`LegPort` holds one unit, its own column of the desired trajectory and
the neighbour values it received; no port can reach another's. Exchanges are matched to the
cycle by their alive counter (``cycle mod 16``), so interleaving of senders never changes what
a unit computes.

A unit whose class has ``needs_all_feedback`` (A-S control: its regressor needs the whole
platform's state, so it is not decentralized) also gets every other leg's FEEDBACK frame of the
cycle: its port listens to all six, keeps the cycle's measurements and, once all are in (or at
the deadline, with ``None`` for a missing one), calls ``unit.observe_command(leg, force_n)``
for every leg (the force of the previous cycle's UNIT/COMMAND frame as the bus carried it;
``None`` if not seen) and ``unit.observe(leg, measurement, desired)`` for each other leg, then
``prepare`` as for any unit. Other units are unaffected.

Lifecycle (:mod:`hil.node.lifecycle`) and monitoring (:mod:`hil.node.monitor`): the node starts
INACTIVE and runs the CiA 402 enable handshake over the command frames (force 0): each drive
is brought to *switched on*; only when every drive of the node is switched on does the node
send *enable operation* to all of them at once, so they reach operation enabled at the same
SYNC and no leg is ever left enabled with a zero force. At the cycle where every drive reports
operation enabled the node goes ACTIVE and the trajectory starts (its index is the cycle
minus that activation cycle). A force other than 0 goes only to a drive whose feedback of the
cycle reported operation enabled. Each cycle the monitor checks feedback, the law and the
decoder's counts; a trip with reaction ``safe_stop`` starts :mod:`hil.node.safe_stop` (STOPPING),
``quick_stop`` sends quick stop at once; when the drives report braked the node is in FAULT
(after a trip) or INACTIVE (normal end of run, which also runs the safe stop) and
``finished`` is True.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence, Set
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import can

from hil.bounded_log import BoundedLog
from hil.controllers.base import Desired, Exchange, LegUnit, Measurement
from hil.errors import ConfigError
from hil.node.joint_window import DesiredRows, LegColumn, TabledRows
from hil.node.lifecycle import Lifecycle, Phase
from hil.node.monitor import Monitor, Trip
from hil.node.safe_stop import Ramp, load_config
from hil.protocol.cia402 import (
    CONTROLWORD,
    ENABLE_SEQUENCE,
    Command,
    EmcyCode,
    State,
    state_from_statusword,
)
from hil.protocol.codec import (
    COMMAND,
    EMCY,
    EXCHANGE,
    FEEDBACK,
    FEEDBACK_FD,
    HEARTBEAT,
    NMT,
    SYNC,
    SYNC_FD,
    UNIT,
    UNIT_HEARTBEAT,
    Decoded,
    Protocol,
    Reason,
)
from hil.protocol.fastpath import Receiver
from hil.protocol.layout import COUNTER_SIGNAL
from hil.protocol.sync import CycleUnwrapper

MODE_CST = 10  # CiA 402 cyclic synchronous torque (force) mode
NMT_START = 0x01
NMT_STOP = 0x02
NMT_OPERATIONAL = 0x05

CONTROLWORD_ENABLE_OPERATION = CONTROLWORD[Command.ENABLE_OPERATION]
# Enum members as module constants for the hot path: on CPython 3.11 reading ``Phase.ACTIVE``
# (a class attribute through EnumType) costs about 0.1 us, a module constant a tenth of it, and
# the node tests the phase and the drive state several times per frame.
_INACTIVE, _ACTIVE, _STOPPING, _FAULT = Phase.INACTIVE, Phase.ACTIVE, Phase.STOPPING, Phase.FAULT
_OPERATION_ENABLED = State.OPERATION_ENABLED
_BRAKED = frozenset({State.SWITCH_ON_DISABLED, State.FAULT, State.NOT_READY_TO_SWITCH_ON})
_FAULTED = frozenset({State.FAULT, State.FAULT_REACTION_ACTIVE})

_NO_EXCHANGE = Exchange(0.0, 0.0)  # a neighbour never heard from (immutable, shared)
_FEEDBACK_ORDER = (COUNTER_SIGNAL, "status", "position_m", "velocity_m_s")
_EXCHANGE_ORDER = (COUNTER_SIGNAL, "c_dq", "c_dq_rate")
_UNIT_ORDER = (*_EXCHANGE_ORDER, "force_n")
_NO_LEGS: frozenset[int] = frozenset()
_NO_EVENTS: Mapping[str, int] = MappingProxyType(
    dict.fromkeys(("counter_jump", "stale", "crc_failure", "sync_overrun"), 0)
)

CycleHook = Callable[[int, int, int, float, LegUnit], None]
"""Called after each command of the control law on the trajectory: (cycle, trajectory step,
leg, force_n, unit) -- for logging only. The step is the cycle minus the activation cycle."""


def _never(msg: can.Message) -> None:
    """The receiver of a frame without E2E: every frame takes the checked path."""
    return None


def neighbours(leg: int, leg_count: int = 6) -> tuple[int, int]:
    """Legs i-1 and i+1, cyclic (eq. 9 wraps n -> 1), 1-based."""
    return (leg - 2) % leg_count + 1, leg % leg_count + 1


@dataclass
class PortStats:
    feedback_missing: int = 0
    cycles_missed: int = 0  # a new SYNC came before this unit sent its command
    neighbour_stale: int = 0
    force_saturated: int = 0
    exchange_saturated: int = 0
    force_withheld: int = 0  # law ran but the drive was not operation enabled: force 0 sent
    feedback_late: int = 0
    cycles_held: int = 0  # law gave no force (it failed): nothing sent, the drive holds


@dataclass
class LegPort:
    """One leg unit with what it alone may see: its desired column and received neighbours."""

    leg: int
    unit: LegUnit
    desired: LegColumn  # this leg's q^d, q_dot^d, q_ddot^d per trajectory step
    prev_leg: int
    next_leg: int
    received: dict[int, dict[int, Exchange]] = field(default_factory=dict)  # leg -> cycle -> ex
    held: dict[int, Exchange] = field(default_factory=dict)
    prepared_cycle: int = -1
    done_cycle: int = -1
    stats: PortStats = field(default_factory=PortStats)
    # units with needs_all_feedback: every leg's desired rows and this cycle's measurements
    desired_all: DesiredRows | None = None
    observed: dict[int, Measurement] = field(default_factory=dict)
    observed_cycle: int = -1
    others_missing: int = 0  # other legs' feedback frames missing at prepare time
    commands: dict[int, tuple[int, float]] = field(default_factory=dict)  # leg -> (cycle, N)
    drive_state: State | None = None  # as this cycle's (or the last) feedback reported
    fed_cycle: int = -1  # cycle of the last valid feedback
    late_cycle: int = -1  # a feedback of an older cycle arrived in this cycle
    measurement: Measurement | None = None  # the last valid one
    pending_desired: Desired | None = None  # classical: desired of the prepared cycle

    def store(self, leg: int, cycle: int, value: Exchange) -> None:
        """Keep ``value`` as the neighbour's exchange of ``cycle``; forget every one older
        than ``cycle - 2`` (no list built per frame)."""
        per_cycle = self.received.get(leg)
        if per_cycle is None:
            per_cycle = self.received[leg] = {}
        per_cycle[cycle] = value
        if cycle - 3 in per_cycle:  # the steady state: cycles k-3 .. k held, k-3 goes
            del per_cycle[cycle - 3]
            if len(per_cycle) == 3 and cycle - 1 in per_cycle and cycle - 2 in per_cycle:
                return  # exactly k-2 .. k left: nothing older
        keep = cycle - 2
        while True:
            oldest = min(per_cycle)
            if oldest >= keep:
                return
            del per_cycle[oldest]

    def fresh(self, leg: int, cycle: int) -> bool:
        per_cycle = self.received.get(leg)
        return per_cycle is not None and cycle in per_cycle

    def neighbour(self, leg: int, cycle: int) -> tuple[Exchange, bool]:
        """The neighbour's exchange of ``cycle``, else the last one held (stale)."""
        per_cycle = self.received.get(leg)
        got = None if per_cycle is None else per_cycle.get(cycle)
        if got is not None:
            self.held[leg] = got
            return got, True
        return self.held.get(leg, _NO_EXCHANGE), False


class ControllerNode:
    """Leg units on one bus; with ``sync_master`` it also sends the SYNC of each cycle."""

    def __init__(
        self,
        units: dict[int, LegUnit],
        desired: DesiredRows | Sequence[tuple[Desired, ...]],
        bus: can.BusABC,
        protocol: Protocol,
        *,
        fd: bool,
        period_s: float,
        force_limit_n: float,
        sync_master: bool = True,
        leg_count: int = 6,
        on_command: CycleHook | None = None,
        stroke_m: tuple[float, float] = (0.0, math.inf),
        monitor: Mapping[str, Any] | None = None,
        safe_stop: Mapping[str, Any] | None = None,
        stop_at_end: bool = True,
    ) -> None:
        self.bus = bus
        self.protocol = protocol
        self.decoder = protocol.decoder()
        self.fd = fd
        self.period_s = period_s
        self.sync_master = sync_master
        self.on_command = on_command
        self.cycle = -1
        self.rejected: BoundedLog[str] = BoundedLog()  # details; counts in ``rejections``
        self.rejections: Counter[str] = Counter()
        self.own_echoes = 0
        force_sig = protocol.message((UNIT if fd else COMMAND).format(leg=1)).signal("force_n")
        self.force_limit_n = min(force_limit_n, float(force_sig.maximum), -float(force_sig.minimum))
        ex_msg = protocol.message((UNIT if fd else EXCHANGE).format(leg=1))
        self._c_dq_max = float(ex_msg.signal("c_dq").maximum)
        self._c_dq_rate_max = float(ex_msg.signal("c_dq_rate").maximum)
        self._sync_id = protocol.message(SYNC_FD if fd else SYNC).frame_id
        self._sync_cycles = CycleUnwrapper()  # a non-master: the master's SYNC counters
        self.ports: dict[int, LegPort] = {}
        self._feedback: dict[int, LegPort] = {}
        self._feedback_all: dict[int, tuple[int, list[LegPort]]] = {}  # fid -> (leg, ports)
        self._exchange: dict[int, tuple[int, list[LegPort]]] = {}  # frame id -> (leg, ports)
        self._commands_seen: dict[int, set[int]] = {}
        # by trajectory step (hil.node.joint_window: evaluated in blocks as the run reaches them)
        self.desired_rows = desired if isinstance(desired, DesiredRows) else TabledRows(desired)
        self.steps = len(self.desired_rows)  # trajectory length, cycles
        fb_pattern = FEEDBACK_FD if fd else FEEDBACK
        ex_pattern = UNIT if fd else EXCHANGE
        for leg, unit in sorted(units.items()):
            if not 1 <= leg <= leg_count:
                raise ConfigError(f"legs: value {leg} outside 1 .. {leg_count}")
            prev_leg, next_leg = neighbours(leg, leg_count)
            port = LegPort(leg, unit, self.desired_rows.column(leg), prev_leg, next_leg)
            self.ports[leg] = port
            if unit.needs_all_feedback:
                port.desired_all = self.desired_rows
                for other in range(1, leg_count + 1):
                    fid = protocol.message(fb_pattern.format(leg=other)).frame_id
                    self._feedback_all.setdefault(fid, (other, []))[1].append(port)
            else:
                self._feedback[protocol.message(fb_pattern.format(leg=leg)).frame_id] = port
            for nb in (prev_leg, next_leg):
                fid = protocol.message(ex_pattern.format(leg=nb)).frame_id
                self._exchange.setdefault(fid, (nb, []))[1].append(port)
        self._own_feedback_ids = {
            protocol.message(fb_pattern.format(leg=leg)).frame_id: leg for leg in self.ports
        }
        counter_start = protocol.message(ex_pattern.format(leg=1)).signal(COUNTER_SIGNAL).start
        self._unit_counter_at = divmod(counter_start, 8)  # (byte, bit) of the alive counter
        self._own_unit_ids = frozenset(
            protocol.message(ex_pattern.format(leg=leg)).frame_id for leg in self.ports
        )
        self._command_watch = [p for p in self.ports.values() if p.desired_all is not None]
        # every node watches all six drives' states: a drive that leaves operation enabled
        # stops every controller process (one that hosts other legs too), and the master ends
        # the run only when every drive is braked
        watched = range(1, leg_count + 1)
        self.watched_states: dict[int, State | None] = dict.fromkeys(watched)
        self._other_feedback = {
            protocol.message(fb_pattern.format(leg=leg)).frame_id: leg
            for leg in watched
            if leg not in self.ports and not self._feedback_all
        }
        # remote legs' command frames (another process hosts them): the master waits for them
        self._command_ids = {
            protocol.message((UNIT if fd else COMMAND).format(leg=leg)).frame_id: leg
            for leg in range(1, leg_count + 1)
        }
        self._emcy_ids = {
            protocol.message(EMCY.format(leg=leg)).frame_id: leg for leg in range(1, leg_count + 1)
        }
        self.leg_count = leg_count
        self._nmt_id = protocol.message(NMT).frame_id
        self.started = False
        self.stopped = False  # NMT stop received (a node that is not the master)
        self.present: set[str] = set()  # nodes whose heartbeat answered the NMT start
        self._heartbeats = {
            protocol.message(HEARTBEAT.format(leg=leg)).frame_id: f"DRIVE_{leg}"
            for leg in range(1, leg_count + 1)
        }
        self._heartbeats.update(
            {
                protocol.message(UNIT_HEARTBEAT.format(leg=leg)).frame_id: f"LEG_UNIT_{leg}"
                for leg in range(1, leg_count + 1)
                if leg not in self.ports
            }
        )
        self.expected_nodes = frozenset(self._heartbeats.values())
        # What this node subscribes to (kernel filters and the check in handle()). The master
        # neither needs its own SYNC back nor the commands of the legs it hosts (it knows what
        # it sent); it waits for the other legs' commands and every node's heartbeat. Every
        # node listens to every drive's EMCY: a drive fault anywhere stops the platform.
        ids = {
            self._nmt_id,
            *self._feedback,
            *self._feedback_all,
            *self._other_feedback,
            *self._exchange,
            *self._emcy_ids,
        }
        if not sync_master:
            ids.add(self._sync_id)
        else:
            ids |= {fid for fid, leg in self._command_ids.items() if leg not in self.ports}
            ids |= set(self._heartbeats)
        if self._command_watch:
            ids |= set(self._command_ids)  # every leg's command, for needs_all_feedback units
        self._listened = frozenset(ids)
        # lifecycle, monitoring, safe stop
        name = "controller" + (" (SYNC master)" if sync_master else "")
        self.lifecycle = Lifecycle(f"{name} legs {sorted(self.ports)}")
        self.monitor = Monitor(
            monitor,
            legs=tuple(sorted(self.ports)),
            period_s=period_s,
            stroke_m=stroke_m,
            force_limit_n=self.force_limit_n,
        )
        self.stop_config = load_config(safe_stop)
        self.stop_at_end = stop_at_end
        self.ramp: Ramp | None = None
        self.stop_phase: str | None = None  # "ramp", "quick_stop", "disable" while STOPPING
        self.stop_reason = ""
        self._stop_target = Phase.FAULT
        self._stop_phase_cycle = -1
        self.finished = False
        self._final_controlword = CONTROLWORD[Command.DISABLE_VOLTAGE]
        self.stop_log: list[tuple[int, str]] = []  # (cycle, stop phase entered)
        self.emcy_received: BoundedLog[dict[str, int]] = BoundedLog()
        self._emcy_text: dict[int, str] = {}  # leg -> the last EMCY's description
        self._events_seen: dict[str, int] = {}
        self._overruns = 0
        self._events_marker = (0, 0, 0)  # decoder events + overruns at the last cycle's end
        self._gain_every = int(self.monitor.config["gains"]["every_cycles"])
        self._legs = frozenset(self.ports)
        # The hot path (handle()): a unit's own feedback and its neighbours' exchange frames,
        # decoded by the decoder's compiled receivers straight into the values the handler
        # takes; any frame that is not the common good one goes through decode() as before.
        self._hot: dict[int, tuple[Receiver, Callable[[Any, tuple[Any, ...]], None], Any]] = {}
        self._hot_order: dict[int, tuple[str, ...]] = {}
        ex_order = _UNIT_ORDER if fd else _EXCHANGE_ORDER
        for fid, port in self._feedback.items():
            self._add_hot(fid, _FEEDBACK_ORDER, self._on_feedback, port)
        for fid, (nb, listeners) in self._exchange.items():
            entry = (nb, listeners, self._command_ids[fid] if fd else 0)
            self._add_hot(fid, ex_order, self._on_exchange, entry)
        # typed encoders of the law's frames, one compiled call each (the same bytes as
        # encode_unit_frame / encode_command / encode_exchange)
        self._framers = {  # (counter, force_n[, c_dq, c_dq_rate]): mode and controlword fixed
            leg: protocol.framer(
                UNIT if fd else COMMAND,
                leg,
                mode=MODE_CST,
                controlword=CONTROLWORD_ENABLE_OPERATION,
            )
            for leg in self.ports
        }
        self._exchange_framers = (
            {} if fd else {leg: protocol.framer(EXCHANGE, leg) for leg in self.ports}
        )

    def _add_hot(
        self,
        fid: int,
        order: tuple[str, ...],
        handler: Callable[[Any, tuple[Any, ...]], None],
        target: Any,
    ) -> None:
        layout = self.protocol.by_id(fid)
        receive: Receiver = _never
        if layout is not None and layout.is_e2e:  # (the contract has E2E on every one)
            receive = self.decoder.receiver(layout.name, order)
        self._hot[fid] = (receive, handler, target)
        self._hot_order[fid] = order

    @property
    def unexpected(self) -> int:
        """Frames on identifiers this node does not listen to (not its own echoes)."""
        return self.rejections["not_subscribed"]

    # --- bus plumbing ------------------------------------------------------------------------
    def can_filters(self) -> list[dict[str, int]]:
        """Kernel filters: NMT, own feedback (every leg's for a ``needs_all_feedback`` unit),
        neighbours' exchange, every drive's EMCY; SYNC (not the master); the other legs'
        commands and the heartbeats (the master).

        The node's bus must receive its own frames (``receive_own_messages=True``): a unit's
        exchange reaches a neighbour hosted in the same process through the bus, like any other.
        """
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._listened)]

    def _send(self, msg: can.Message) -> None:
        cycle = self.cycle
        msg.timestamp = (cycle if cycle > 0 else 0) * self.period_s
        fid = msg.arbitration_id
        if fid in self._own_unit_ids:
            # our own unit frame comes back (a co-hosted neighbour's exchange): it must carry
            # exactly this alive counter. A cycle this node skipped (a law that gave no force,
            # a deadline) is then no counter gap, which would read as frames lost on the bus,
            # while a replay or a copy of our frame is still refused as stale
            byte, shift = self._unit_counter_at
            self.decoder.expect(fid, (msg.data[byte] >> shift) & 0x0F)
        self.bus.send(msg)

    # --- start-up handshake ------------------------------------------------------------------
    def start_network(self) -> None:
        """Master: NMT 'start all nodes' (repeat it until :meth:`network_ready`); the master's
        own units answer like every other node."""
        if not self.sync_master:
            raise ConfigError("start_network: this controller node is not the SYNC master")
        self._send(self.protocol.encode(NMT, {"command": NMT_START, "node_id": 0}))
        self._announce()

    def stop_network(self) -> None:
        """Master, after the run: NMT 'stop all nodes' (the emulator and the other controller
        processes end their loops on it)."""
        self._send(self.protocol.encode(NMT, {"command": NMT_STOP, "node_id": 0}))

    def network_ready(self) -> bool:
        return self.expected_nodes <= self.present

    def missing_nodes(self) -> list[str]:
        return sorted(self.expected_nodes - self.present)

    def _announce(self) -> None:
        if self.started:
            return
        self.started = True
        for leg in self.ports:
            self._send(
                self.protocol.encode(UNIT_HEARTBEAT.format(leg=leg), {"state": NMT_OPERATIONAL})
            )

    @property
    def max_cycles(self) -> int:
        """Upper bound of the SYNC cycles of a run: enable handshake, trajectory, stop."""
        c = self.monitor.config
        stop_s = (
            c["velocity"]["limit_m_s"] / self.stop_config["decel_m_s2"]
            + self.stop_config["hold_cycles"] * self.period_s
            + 2 * self.stop_config["quick_stop_timeout_s"]
        )
        return c["enable"]["timeout_cycles"] + self.steps + math.ceil(stop_s / self.period_s) + 20

    @property
    def phase(self) -> Phase:
        return self.lifecycle.phase

    # --- SYNC master -------------------------------------------------------------------------
    def send_sync(self, cycle: int) -> None:
        """Master: begin cycle ``cycle`` and send its SYNC."""
        self.begin_cycle(cycle)
        self._send(self.protocol.encode_sync(cycle, fd=self.fd))

    def begin_cycle(self, cycle: int) -> None:
        """Master: cycle ``cycle`` begins, its SYNC sent by :meth:`send_sync` or by the kernel
        (:mod:`hil.bus.kernel_sync`: the master then starts each cycle on its SYNC received)."""
        if not self.sync_master:
            raise ConfigError("send_sync: this controller node is not the SYNC master")
        self._commands_seen.setdefault(cycle, set())
        for old in [c for c in self._commands_seen if c < cycle - 2]:
            del self._commands_seen[old]  # bounded memory on a long realtime run
        self._on_sync(cycle)  # our own frames are not looped back to us

    @property
    def sync_frame_id(self) -> int:
        return self._sync_id

    def cycle_complete(self, cycle: int) -> bool:
        """True once every leg's command of ``cycle`` was sent or seen on the bus."""
        return len(self._commands_seen.get(cycle, ())) == self.leg_count

    def note_overrun(self, cycle: int, missed: int) -> None:
        """Realtime master: a SYNC came ``missed`` periods late (counted by the monitor)."""
        self._overruns += max(missed, 1)

    # --- receiving ---------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """React to one received frame; a bad or unexpected frame is counted, never raised."""
        fid = msg.arbitration_id
        hot = self._hot.get(fid)
        if hot is not None:
            values = hot[0](msg)  # every check of decode(); None: not the common good frame
            if values is not None:
                hot[1](hot[2], values)
                return
        if fid not in self._listened:  # (an extended or error frame on a listened id: decoder)
            if not msg.is_rx and not msg.is_error_frame:
                self.own_echoes += 1  # our own frame back (receive_own_messages): not news
                return
            self.rejections["not_subscribed"] += 1
            return
        result = self.decoder.decode(msg)
        if not isinstance(result, Decoded):
            self.rejections[result.reason.value] += 1
            self.rejected.append(str(result))
            return
        if hot is not None:  # a hot frame the receiver left to decode() (first frame, a jump)
            decoded = result.values
            hot[1](hot[2], tuple(decoded[name] for name in self._hot_order[fid]))
            return
        if fid == self._sync_id:
            if not self.sync_master:
                self._on_sync_counter(int(result.values["cycle_counter"]))
            return
        if fid == self._nmt_id:
            command = result.values["command"]
            if not self.sync_master and command == NMT_START:
                self._announce()
            elif not self.sync_master and command == NMT_STOP:
                self.stopped = True
            return
        emcy_leg = self._emcy_ids.get(fid)
        if emcy_leg is not None:
            self._on_emcy(emcy_leg, result)
            return
        node = self._heartbeats.get(fid)
        if node is not None:
            if result.values["state"] == NMT_OPERATIONAL:
                self.present.add(node)
            return
        watched = self._feedback_all.get(fid)
        if watched is not None:
            if watched[0] not in self.ports:
                self._watch_state(watched[0], result)
            for p in watched[1]:
                self._on_any_feedback(p, watched[0], result)
            return
        other = self._other_feedback.get(fid)
        if other is not None:
            self._watch_state(other, result)
            return
        leg = self._command_ids.get(fid)
        if leg is not None and self.sync_master and result.counter is not None:
            self._note_command(leg, int(result.counter))
        if leg is not None and self._command_watch and result.counter is not None:
            commanded = (self._cycle_of(int(result.counter)), float(result.values["force_n"]))
            for p in self._command_watch:
                p.commands[leg] = commanded

    def _on_exchange(self, entry: tuple[int, list[LegPort], int], values: tuple[Any, ...]) -> None:
        """A neighbour's EXCHANGE (classical) or UNIT frame (fd: it also carries the leg's
        command, which the master counts for the cycle and ``needs_all_feedback`` units see)."""
        nb, ports, leg = entry
        counter = int(values[0])
        value = Exchange(float(values[1]), float(values[2]))
        cycle = self._cycle_of(counter)
        if not self.fd:
            for p in ports:
                p.store(nb, cycle, value)
                self._try_finish(p)
            return  # classical EXCHANGE frames carry no command
        for p in ports:
            p.store(nb, cycle, value)
        if self.sync_master:
            self._note_command(leg, counter)
        if self._command_watch:
            commanded = (cycle, float(values[3]))
            for p in self._command_watch:
                p.commands[leg] = commanded

    def _on_emcy(self, leg: int, emcy: Decoded) -> None:
        """An EMCY is diagnosis, not the trigger: the drive's state comes from its statusword
        (cyclic, alive-counted, CRC-checked every period), which trips the ``drive`` check in
        the same cycle; the EMCY's text is added to that trip's reason. So a forged EMCY
        that happened to pass its CRC (1 in 256 x its range check; an event frame has no
        counter history) is recorded, never acted on."""
        values = {k: int(v) for k, v in emcy.values.items()}
        values["leg"] = leg
        values["cycle"] = self.cycle
        self.emcy_received.append(values)
        code = values["error_code"]
        if code == EmcyCode.NO_ERROR:
            self._emcy_text.pop(leg, None)  # error reset
            return
        try:
            label = EmcyCode(code).name.lower().replace("_", " ")
        except ValueError:
            label = "unknown code"
        self._emcy_text[leg] = (
            f"EMCY 0x{code:04X} ({label}), error register 0x{values['error_register']:02X}, "
            f"reason {values['reason']}"
        )

    def _drive_trip(self, port: LegPort, what: str) -> None:
        emcy = self._emcy_text.get(port.leg)
        self._apply(self.monitor.drive(self.cycle, port.leg, what + (f" ({emcy})" if emcy else "")))

    def _watch_state(self, leg: int, fb: Decoded) -> None:
        """A drive another node commands: its state is kept (the master ends the run on it)
        and, while active, one that leaves operation enabled stops this node too."""
        state = state_from_statusword(int(fb.values["status"]))
        previous = self.watched_states.get(leg)
        self.watched_states[leg] = state
        if (
            self.phase is _ACTIVE
            and previous is _OPERATION_ENABLED
            and state is not _OPERATION_ENABLED
        ):
            label = state.label if state else "undefined"
            self._apply(
                self.monitor.drive(
                    self.cycle, leg, f"drive (of another node) left operation enabled: now {label}"
                )
            )

    def _on_sync_counter(self, counter: int) -> None:
        """The master's SYNC (this node is not the master): its CiA 301 counter (1..240) is
        unwrapped by counting wraps (:class:`hil.protocol.sync.CycleUnwrapper`); SYNCs lost in
        between are cycles without a command; a repeat or an older SYNC is counted
        (``stale_sync``) and ignored."""
        sync = self._sync_cycles.update(counter)
        if sync.stale:
            self.rejections["stale_sync"] += 1
            self.rejected.append(
                f"SYNC counter {counter} (cycle {sync.cycle}) after cycle {self.cycle}: "
                "a repeat or an older SYNC, ignored"
            )
            return
        self._on_sync(sync.cycle)

    def _on_sync(self, cycle: int) -> None:
        previous = self.cycle
        if previous >= 0:
            for port in self.ports.values():
                if port.done_cycle != previous:
                    port.stats.cycles_missed += 1  # no command for it: the drive holds the last
            self._end_of_cycle(previous)
        self.cycle = cycle
        self._advance_phase(cycle)

    def _cycle_of(self, counter: int) -> int:
        """The latest cycle <= the current one whose alive counter is ``counter``."""
        return self.cycle - ((self.cycle - counter) % 16)

    def _note_command(self, leg: int, counter: int) -> None:
        seen = self._commands_seen
        cycle = self.cycle
        if cycle >= 0 and cycle % 16 == counter and cycle in seen:
            seen[cycle].add(leg)
            return
        cycle -= 1
        if cycle >= 0 and cycle % 16 == counter and cycle in seen:
            seen[cycle].add(leg)

    # --- lifecycle ---------------------------------------------------------------------------
    def step_of(self, cycle: int) -> int | None:
        """Trajectory step of ``cycle`` (None before activation)."""
        active = self.lifecycle.active_cycle
        return None if active is None else cycle - active

    def _end_of_cycle(self, cycle: int) -> None:
        """After cycle ``cycle``'s traffic (at the next SYNC): the per-cycle checks."""
        d = self.decoder
        marker = (d.jumps_accepted, d.rejected, self._overruns)
        if marker == self._events_marker:
            events = _NO_EVENTS  # no rejection, accepted jump or overrun since the last cycle
        else:
            self._events_marker = marker
            rejections = d.rejections
            counts = {
                "counter_jump": d.jumps_accepted + rejections[Reason.COUNTER_JUMP],
                "stale": rejections[Reason.STALE],
                "crc_failure": rejections[Reason.BAD_CRC],
                "sync_overrun": self._overruns,
            }
            events = {k: v - self._events_seen.get(k, 0) for k, v in counts.items()}
            self._events_seen = counts
        phase = self.lifecycle.phase
        if phase is _FAULT or self.finished:
            return
        all_fed, any_late = True, False  # the common case: no set built
        for p in self.ports.values():
            if p.fed_cycle != cycle:
                all_fed = False
            if p.late_cycle == cycle:
                any_late = True
        fed: Set[int] = self._legs
        if not all_fed and phase is not _INACTIVE:
            # (before activation the enable timeout supervises feedback: every leg is fed)
            fed = {leg for leg, p in self.ports.items() if p.fed_cycle == cycle}
        late: Set[int] = _NO_LEGS
        if any_late:
            late = {leg for leg, p in self.ports.items() if p.late_cycle == cycle}
        for trip in self.monitor.end_of_cycle(cycle, fed, late, events):
            self._apply(trip)

    def _advance_phase(self, cycle: int) -> None:
        """At SYNC ``cycle``: end of the trajectory, progress of a stop, enable timeout."""
        phase = self.phase
        if phase is _INACTIVE and not self.finished:
            waiting = [
                f"leg {leg} {p.drive_state.label if p.drive_state else 'no feedback'}"
                for leg, p in self.ports.items()
                if p.drive_state is not _OPERATION_ENABLED
            ]
            trip = self.monitor.enable_timeout(cycle, ", ".join(waiting))
            if trip is not None:
                self._apply(trip)
        elif phase is _ACTIVE:
            step = self.step_of(cycle)
            if step is not None and step >= self.steps:
                if self.stop_at_end:
                    self._begin_stop("end of run", Phase.INACTIVE, cycle, ramp=True)
                else:
                    self.lifecycle.go(Phase.STOPPING, cycle, "end of run (no stop)")
                    self.lifecycle.go(Phase.INACTIVE, cycle, "end of run")
                    self.finished = True
        elif phase is _STOPPING:
            self._progress_stop(cycle)

    def _progress_stop(self, cycle: int) -> None:
        cfg = self.stop_config
        since_s = (cycle - self._stop_phase_cycle) * self.period_s
        if self.stop_phase in ("ramp", "hold"):
            ramp = self.ramp
            if ramp is not None and cycle > ramp.end_cycle:
                self.stop_phase = "hold"
                if cycle > ramp.end_cycle + cfg["hold_cycles"]:
                    self._enter("quick_stop", cycle)
        elif self.stop_phase == "quick_stop":
            if self._all_braked():
                self._complete_stop(cycle)
            elif since_s > cfg["quick_stop_timeout_s"]:
                self._enter("disable", cycle)
        elif self.stop_phase == "disable" and (
            self._all_braked() or since_s > cfg["quick_stop_timeout_s"]
        ):
            self._complete_stop(cycle)

    def _enter(self, stop_phase: str, cycle: int) -> None:
        self.stop_phase = stop_phase
        self._stop_phase_cycle = cycle
        self.stop_log.append((cycle, stop_phase))

    def _all_braked(self) -> bool:
        """Every drive this node watches reports a braked state: the SYNC master watches all
        six (it ends the run for every node), another node its own."""
        return all(s in _BRAKED for s in self.watched_states.values())

    def _complete_stop(self, cycle: int) -> None:
        if self.stop_phase == "quick_stop":
            self._final_controlword = CONTROLWORD[Command.QUICK_STOP]
        braked = self._all_braked()
        how = "drives braked" if braked else "drives did not all report braked"
        self.lifecycle.go(
            self._stop_target, cycle, f"stop complete ({how}) after: {self.stop_reason}"
        )
        self.stop_phase = None
        self.finished = True

    def _begin_stop(self, reason: str, target: Phase, cycle: int, *, ramp: bool) -> None:
        self.stop_reason = reason
        self._stop_target = target
        self.lifecycle.go(Phase.STOPPING, cycle, reason)
        if not ramp:
            self._enter("quick_stop", cycle)
            return
        # Every leg gets a ramp (a unit with needs_all_feedback uses all six). Start: the leg's
        # last measurement (own legs; other legs as a needs_all_feedback unit observed them),
        # else its desired values. Duration: from every leg's desired speed, so that nodes
        # hosting different legs stop together; after a trip also from the measured speeds.
        step = self.step_of(cycle) or 0
        row = self.desired_rows.row(min(max(step, 0), self.steps - 1)) if self.steps else ()
        fastest = max((abs(d.q_dot_m_s) for d in row), default=0.0)
        observed: dict[int, Measurement] = {}
        for port in self._command_watch:
            observed.update(port.observed)
        state: dict[int, tuple[float, float]] = {}
        for leg in range(1, self.leg_count + 1):
            own = self.ports.get(leg)
            m = own.measurement if own is not None else observed.get(leg)
            if m is not None:
                state[leg] = (m.q_m, m.q_dot_m_s)
                if target is _FAULT and own is not None:
                    fastest = max(fastest, abs(m.q_dot_m_s))
            elif row:
                state[leg] = (row[leg - 1].q_m, row[leg - 1].q_dot_m_s)
        decel = self.stop_config["decel_m_s2"]
        self.ramp = Ramp.plan(cycle, self.period_s, state, decel, duration_s=fastest / decel)
        self._enter("ramp", cycle)

    def _apply(self, trip: Trip | None) -> None:
        """Apply a monitor trip's reaction (warnings are only recorded)."""
        if trip is None or trip.reaction == "warn" or self.finished:
            return
        phase = self.phase
        k = max(self.cycle, 0)
        if phase is _INACTIVE:
            # nothing moves yet (every drive braked or just enabled with force 0): disable
            self.stop_reason = str(trip)
            self.lifecycle.go(Phase.STOPPING, k, str(trip))
            self._stop_target = Phase.FAULT
            self._enter("disable", k)
        elif phase is _ACTIVE:
            self._begin_stop(str(trip), Phase.FAULT, k, ramp=trip.reaction == "safe_stop")
        elif phase is _STOPPING:
            # a trip during the ramp means the controlled stop is not working: quick stop
            self._stop_target = Phase.FAULT
            if self.stop_phase in ("ramp", "hold"):
                self.stop_reason += f"; then {trip}"
                self._enter("quick_stop", k)

    def transitions(self) -> list[dict[str, object]]:
        return self.lifecycle.as_records()

    # --- feedback ------------------------------------------------------------------------------
    def _accept_feedback(
        self, port: LegPort, counter: int, status: int, q_m: float, q_dot_m_s: float
    ) -> Measurement | None:
        """Own feedback (alive counter, statusword, position, velocity) of the current cycle:
        state, measurement and the feedback checks. ``None`` if it is not this cycle's (late:
        counted) or a second one."""
        k = self.cycle
        if k < 0 or counter != k % 16:
            port.late_cycle = k
            port.stats.feedback_late += 1
            if port.fed_cycle != k:  # too late to control with, but the drive state is news
                port.drive_state = state_from_statusword(int(status))
                self.watched_states[port.leg] = port.drive_state
            return None
        if port.fed_cycle == k:
            return None
        port.fed_cycle = k
        state = port.drive_state = state_from_statusword(int(status))
        self.watched_states[port.leg] = state
        m = port.measurement = Measurement(float(q_m), float(q_dot_m_s))
        phase = self.lifecycle.phase
        if phase is _ACTIVE or phase is _STOPPING:
            trip = self.monitor.feedback(k, port.leg, m.q_m, m.q_dot_m_s)
            if trip is not None:
                self._apply(trip)
            if self.lifecycle.phase is _ACTIVE and state is not _OPERATION_ENABLED:
                label = state.label if state else "undefined"
                self._drive_trip(port, f"drive left operation enabled: now {label}")
        elif phase is _INACTIVE and state is not None and state in _FAULTED:
            self._drive_trip(port, f"drive in {state.label} during the enable")
        return m

    def _runs_law(self) -> bool:
        return self.phase is _ACTIVE or (
            self.phase is _STOPPING and self.stop_phase in ("ramp", "hold")
        )

    def _desired(self, port: LegPort, cycle: int) -> Desired | None:
        lifecycle = self.lifecycle
        if lifecycle.phase is _STOPPING and self.ramp is not None:
            return self.ramp.desired(port.leg, cycle)
        active = lifecycle.active_cycle  # step_of(cycle)
        return None if active is None else port.desired.at(cycle - active)

    def _desired_row(self, cycle: int) -> tuple[Desired, ...] | None:
        if self.phase is _STOPPING and self.ramp is not None:
            ramp = self.ramp
            return tuple(ramp.desired(leg, cycle) for leg in range(1, self.leg_count + 1))
        step = self.step_of(cycle)
        if step is None or not 0 <= step < self.steps:
            return None
        return self.desired_rows.row(step)

    def _on_feedback(self, port: LegPort, values: tuple[Any, ...]) -> None:
        """A unit's own FEEDBACK frame: (alive counter, status, position, velocity)."""
        if port.prepared_cycle == self.cycle:
            port.stats.feedback_missing += 1  # a second frame for this cycle: not used
            return
        counter, status, q_m, q_dot_m_s = values
        m = self._accept_feedback(port, counter, status, q_m, q_dot_m_s)
        if m is None:
            port.stats.feedback_missing += 1
            return
        if self.lifecycle.phase is _ACTIVE:  # the common case of _dispatch()
            self._prepare_and_send(port, m)
        else:
            self._dispatch(port, m)

    def _dispatch(self, port: LegPort, m: Measurement) -> None:
        phase = self.lifecycle.phase
        if phase is _INACTIVE:
            self._try_enable()
        elif phase is _ACTIVE or (
            phase is _STOPPING and self.stop_phase in ("ramp", "hold")
        ):  # _runs_law()
            self._prepare_and_send(port, m)
        else:
            self._send_passive(port)

    def _on_any_feedback(self, port: LegPort, leg: int, fb: Decoded) -> None:
        """A ``needs_all_feedback`` port: keep leg ``leg``'s measurement of this cycle; prepare
        once every leg's is in."""
        k = self.cycle
        if leg == port.leg:
            if port.prepared_cycle == k:
                port.stats.feedback_missing += 1
                return
            values = fb.values
            m = self._accept_feedback(
                port,
                int(values[COUNTER_SIGNAL]),
                int(values["status"]),
                values["position_m"],
                values["velocity_m_s"],
            )
            if m is None:
                port.stats.feedback_missing += 1
                return
        elif k < 0 or fb.counter != k % 16:
            return
        if port.observed_cycle != k:
            port.observed = {}
            port.observed_cycle = k
        port.observed[leg] = Measurement(
            float(fb.values["position_m"]), float(fb.values["velocity_m_s"])
        )
        if port.fed_cycle != k:
            return  # own feedback not in yet
        if not self._runs_law():
            if leg == port.leg:
                self._dispatch(port, port.observed[leg])
            return
        if len(port.observed) == self.leg_count:
            self._prepare_observed(port)

    def _prepare_observed(self, port: LegPort) -> None:
        """Hand a ``needs_all_feedback`` unit the other legs' values, then prepare and send."""
        k = self.cycle
        row = self._desired_row(k)
        if row is None:
            return
        for leg in range(1, self.leg_count + 1):
            seen = port.commands.get(leg)
            fresh = seen is not None and seen[0] == k - 1
            port.unit.observe_command(leg, seen[1] if fresh and seen is not None else None)
        for leg in range(1, self.leg_count + 1):
            if leg != port.leg:
                got = port.observed.get(leg)
                if got is None:
                    port.others_missing += 1
                port.unit.observe(leg, got, row[leg - 1])
        self._prepare_and_send(port, port.observed[port.leg])

    # --- commands ------------------------------------------------------------------------------
    def _try_enable(self) -> None:
        """INACTIVE: once every port has this cycle's feedback, either activate (every drive
        operation enabled) or send the next handshake controlword to each drive."""
        k = self.cycle
        if self.finished or any(p.fed_cycle != k for p in self.ports.values()):
            if self.finished:  # after the stop: keep the drives disabled, never re-enable
                for port in self.ports.values():
                    if port.fed_cycle == k:
                        self._send_passive(port)
            return
        states = [p.drive_state for p in self.ports.values()]
        if all(s is _OPERATION_ENABLED for s in states):
            self.lifecycle.go(Phase.ACTIVE, k, "every drive operation enabled")
            for port in self.ports.values():
                if port.prepared_cycle == k or port.measurement is None:
                    continue
                if port.desired_all is not None:
                    if len(port.observed) == self.leg_count and port.observed_cycle == k:
                        self._prepare_observed(port)
                    # else: the other legs' feedback is still coming; it runs then
                else:
                    self._prepare_and_send(port, port.measurement)
            return
        for port in self.ports.values():
            self._send_passive(port)

    def _handshake_controlword(self, port: LegPort) -> int:
        state = port.drive_state
        ready = all(
            p.drive_state in (State.SWITCHED_ON, State.OPERATION_ENABLED)
            for p in self.ports.values()
        )
        if state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
            # enable all at once; one not ready yet: the others wait switched on
            command = Command.ENABLE_OPERATION if ready else Command.SWITCH_ON
        elif state is not None and state in ENABLE_SEQUENCE:
            command = ENABLE_SEQUENCE[state]
        else:
            command = Command.DISABLE_VOLTAGE  # fault, quick stop, not ready: wait
        return CONTROLWORD[command]

    def _passive_controlword(self, port: LegPort) -> int:
        if self.phase is _INACTIVE and not self.finished and self.stop_phase is None:
            return self._handshake_controlword(port)
        if self.stop_phase == "quick_stop":
            return CONTROLWORD[Command.QUICK_STOP]
        if self.finished:
            # after the stop: the controlword that ended it (a node hosting some legs may be
            # done before the master ends the run; the drives stay disabled either way)
            return self._final_controlword
        return CONTROLWORD[Command.DISABLE_VOLTAGE]

    def _send_passive(self, port: LegPort) -> None:
        """Force 0 and the controlword of the phase (handshake, quick stop, disable).

        While the law drives the legs (active, or the safe stop's ramp) a port whose law gave
        no force this cycle sends nothing: its drive holds the last command (CST zero-order
        hold, supervised by the drive's watchdog) -- neither a zero force nor a disable,
        which would drop or brake a moving leg."""
        k = self.cycle
        if port.done_cycle == k:
            return
        if self._runs_law():
            port.prepared_cycle = k
            port.done_cycle = k
            port.stats.cycles_held += 1
            if self.sync_master:
                self._command_seen(k, port.leg)
            return
        port.prepared_cycle = k
        port.done_cycle = k
        cw = self._passive_controlword(port)
        if self.fd:
            msg = self.protocol.encode_unit_frame(
                port.leg,
                force_n=0.0,
                controlword=cw,
                mode=MODE_CST,
                c_dq=0.0,
                c_dq_rate=0.0,
                counter=k % 16,
            )
        else:
            msg = self.protocol.encode_command(
                port.leg, force_n=0.0, controlword=cw, mode=MODE_CST, counter=k % 16
            )
        self._send(msg)
        if self.sync_master:
            self._command_seen(k, port.leg)

    def _law_failed(self, port: LegPort, exc: Exception) -> None:
        """The control law raised (non-finite input/output, a state error): not swallowed --
        recorded with its message, the node reacts (quick stop by default), force 0 sent."""
        self._apply(self.monitor.non_finite(self.cycle, port.leg, f"{type(exc).__name__}: {exc}"))
        port.done_cycle = -1
        self._send_passive(port)

    def _prepare_and_send(self, port: LegPort, measurement: Measurement) -> None:
        k = self.cycle
        lifecycle = self.lifecycle
        desired: Desired | None
        if lifecycle.phase is _STOPPING and self.ramp is not None:
            desired = self.ramp.desired(port.leg, k)
        else:  # _desired(), inline: the column's current block, else the next one
            active = lifecycle.active_cycle
            if active is None:
                desired = None
            else:
                column = port.desired
                block = column.block
                i = k - active - column.start
                desired = block[i] if 0 <= i < len(block) else column.at(k - active)
        if desired is None:
            self._send_passive(port)
            return
        try:
            ex = port.unit.prepare(k * self.period_s, measurement, desired)
        except Exception as exc:  # the law's failure is a monitored fault, acted on
            port.prepared_cycle = k
            self._law_failed(port, exc)
            return
        port.prepared_cycle = k
        c_dq, c_dq_rate = ex
        limit = self._c_dq_max
        if not -limit <= c_dq <= limit:  # _clip(), the common case inline
            c_dq = self._clip(c_dq, limit, port, "exchange")
        limit = self._c_dq_rate_max
        if not -limit <= c_dq_rate <= limit:
            c_dq_rate = self._clip(c_dq_rate, limit, port, "exchange")
        if self.fd:
            prev, ok_p = port.neighbour(port.prev_leg, k - 1)
            nxt, ok_n = port.neighbour(port.next_leg, k - 1)
            if k > 0 and not (ok_p and ok_n):
                port.stats.neighbour_stale += 1
            force = self._finish(port, prev, nxt, measurement, desired)
            if force is None:
                return
            # UNIT_<leg>, mode CST, enable operation: counter, force_n, c_dq, c_dq_rate
            self._send(self._framers[port.leg](k % 16, force, c_dq, c_dq_rate))
            self._command_sent(port, force)
        else:
            # EXCHANGE_<leg>: counter, c_dq, c_dq_rate
            self._send(self._exchange_framers[port.leg](k % 16, c_dq, c_dq_rate))
            port.pending_desired = desired
            self._try_finish(port)

    def _try_finish(self, port: LegPort, *, deadline: bool = False) -> None:
        k = self.cycle
        if port.prepared_cycle != k or port.done_cycle == k:
            return
        if not deadline and not (port.fresh(port.prev_leg, k) and port.fresh(port.next_leg, k)):
            return  # wait for both neighbours of this cycle
        prev, ok_p = port.neighbour(port.prev_leg, k)
        nxt, ok_n = port.neighbour(port.next_leg, k)
        if not (ok_p and ok_n):
            port.stats.neighbour_stale += 1
        if port.measurement is None or port.pending_desired is None:
            return
        force = self._finish(port, prev, nxt, port.measurement, port.pending_desired)
        if force is None:
            return
        # COMMAND_<leg>, mode CST, enable operation: counter, force_n
        self._send(self._framers[port.leg](k % 16, force))
        self._command_sent(port, force)

    def _finish(
        self,
        port: LegPort,
        prev: Exchange,
        nxt: Exchange,
        measurement: Measurement,
        desired: Desired,
    ) -> float | None:
        """The force of eq. (18) after the checks; ``None`` if the law failed (handled)."""
        try:
            force = port.unit.update(prev, nxt)
        except Exception as exc:  # the law's failure is a monitored fault, acted on
            self._law_failed(port, exc)
            return None
        k = self.cycle
        port.done_cycle = k
        monitor = self.monitor
        if (  # the common case costs two comparisons; the monitor counts the rest
            math.fabs(force) >= monitor.force_limit_n
            or monitor.saturated_legs
            or math.fabs(measurement.q_m - desired.q_m) > monitor.tracking_limit_m
        ):
            self._apply(monitor.command(k, port.leg, force, measurement.q_m, desired.q_m))
        if k % self._gain_every == 0:
            self._apply(monitor.gains(k, port.leg, port.unit.adaptive_gains()))
        limit = self.force_limit_n
        clipped = force if -limit <= force <= limit else self._clip(force, limit, port, "force")
        if port.drive_state is not _OPERATION_ENABLED:
            port.stats.force_withheld += 1
            return 0.0  # never a force to a drive that is not operation enabled
        return clipped

    def _command_seen(self, cycle: int, leg: int) -> None:
        """Master: leg ``leg``'s command of ``cycle`` is out (cycle_complete() counts them)."""
        seen = self._commands_seen.get(cycle)
        if seen is None:
            seen = self._commands_seen[cycle] = set()
        seen.add(leg)

    def _command_sent(self, port: LegPort, force: float) -> None:
        if self.sync_master:  # _command_seen(), inline
            seen = self._commands_seen.get(self.cycle)
            if seen is None:
                seen = self._commands_seen[self.cycle] = set()
            seen.add(port.leg)
        if self.on_command is None:
            return
        lifecycle = self.lifecycle
        active = lifecycle.active_cycle  # step_of(cycle)
        if active is not None and lifecycle.phase is _ACTIVE:
            step = self.cycle - active
            if 0 <= step < self.steps:
                self.on_command(self.cycle, step, port.leg, force, port.unit)

    @staticmethod
    def _clip(value: float, limit: float, port: LegPort, what: str) -> float:
        if math.fabs(value) <= limit:
            return value
        if what == "force":
            port.stats.force_saturated += 1
        else:
            port.stats.exchange_saturated += 1
        return math.copysign(limit, value)

    def in_slack(self, until: float) -> None:
        """Slack work (a realtime master once the cycle's commands are out; a lock-step loop
        between two cycles, ``until`` infinite): the desired trajectory's next block computed
        ahead (:mod:`hil.node.joint_window`), in pieces, as far as they fit before ``until``
        (``time.monotonic()``); what is left is computed when its first step comes."""
        active = self.lifecycle.active_cycle
        step = -1 if active is None else self.cycle - active  # before activation: block 0
        if step < self.steps:
            self.desired_rows.prefetch(step, until)

    def on_deadline(self) -> None:
        """The cycle's traffic is over (lock-step quiescence, or a timeout): units still
        waiting for a neighbour compute with the values they hold; a unit without its own
        feedback sends nothing (the drive holds its last command); before activation the
        drives whose feedback came get their handshake controlword."""
        k = self.cycle
        if k < 0:
            return
        if self.phase is _INACTIVE or not self._runs_law():
            for port in self.ports.values():
                if port.fed_cycle == k and port.done_cycle != k:
                    self._send_passive(port)
                elif port.fed_cycle != k:
                    port.stats.feedback_missing += 1
            return
        for port in self.ports.values():
            if self.fd and port.prepared_cycle == k:
                continue  # the common case: nothing below applies to this port
            if (
                port.prepared_cycle != k
                and port.desired_all is not None
                and port.observed_cycle == k
                and port.leg in port.observed
                and port.fed_cycle == k
            ):
                self._prepare_observed(port)  # own feedback in, another leg's missing
            if port.prepared_cycle != k:
                port.stats.feedback_missing += 1
                continue
            if not self.fd:
                self._try_finish(port, deadline=True)
