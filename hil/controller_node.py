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
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can

from hil.controllers.base import Desired, Exchange, LegUnit, Measurement
from hil.errors import ConfigError
from hil.protocol.codec import (
    COMMAND,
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
)

MODE_CST = 10  # CiA 402 cyclic synchronous torque (force) mode
NMT_START = 0x01
NMT_OPERATIONAL = 0x05

CONTROLWORD_ENABLE_OPERATION = 0x0F

CycleHook = Callable[[int, int, float, LegUnit], None]
"""Called after each command: (cycle, leg, force_n, unit) -- for logging only."""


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


@dataclass
class LegPort:
    """One leg unit with what it alone may see: its desired column and received neighbours."""

    leg: int
    unit: LegUnit
    desired: tuple[Desired, ...]  # this leg's q^d, q_dot^d, q_ddot^d per cycle (own copy)
    prev_leg: int
    next_leg: int
    received: dict[int, dict[int, Exchange]] = field(default_factory=dict)  # leg -> cycle -> ex
    held: dict[int, Exchange] = field(default_factory=dict)
    prepared_cycle: int = -1
    done_cycle: int = -1
    stats: PortStats = field(default_factory=PortStats)
    # units with needs_all_feedback: every leg's desired rows and this cycle's measurements
    desired_all: tuple[tuple[Desired, ...], ...] | None = None
    observed: dict[int, Measurement] = field(default_factory=dict)
    observed_cycle: int = -1
    others_missing: int = 0  # other legs' feedback frames missing at prepare time
    commands: dict[int, tuple[int, float]] = field(default_factory=dict)  # leg -> (cycle, N)

    def store(self, leg: int, cycle: int, value: Exchange) -> None:
        per_cycle = self.received.setdefault(leg, {})
        per_cycle[cycle] = value
        for old in [c for c in per_cycle if c < cycle - 2]:
            del per_cycle[old]

    def fresh(self, leg: int, cycle: int) -> bool:
        per_cycle = self.received.get(leg)
        return per_cycle is not None and cycle in per_cycle

    def neighbour(self, leg: int, cycle: int) -> tuple[Exchange, bool]:
        """The neighbour's exchange of ``cycle``, else the last one held (stale)."""
        got = self.received.get(leg, {}).get(cycle)
        if got is not None:
            self.held[leg] = got
            return got, True
        return self.held.get(leg, Exchange(0.0, 0.0)), False


class ControllerNode:
    """Leg units on one bus; with ``sync_master`` it also sends the SYNC of each cycle."""

    def __init__(
        self,
        units: dict[int, LegUnit],
        desired: Sequence[tuple[Desired, ...]],
        bus: can.BusABC,
        protocol: Protocol,
        *,
        fd: bool,
        period_s: float,
        force_limit_n: float,
        sync_master: bool = True,
        leg_count: int = 6,
        on_command: CycleHook | None = None,
    ) -> None:
        self.bus = bus
        self.protocol = protocol
        self.decoder = protocol.decoder()
        self.fd = fd
        self.period_s = period_s
        self.sync_master = sync_master
        self.on_command = on_command
        self.cycle = -1
        self.rejected: list[str] = []
        self.rejections: Counter[str] = Counter()
        self.unexpected = 0
        force_sig = protocol.message((UNIT if fd else COMMAND).format(leg=1)).signal("force_n")
        self.force_limit_n = min(force_limit_n, float(force_sig.maximum), -float(force_sig.minimum))
        ex_msg = protocol.message((UNIT if fd else EXCHANGE).format(leg=1))
        self._c_dq_max = float(ex_msg.signal("c_dq").maximum)
        self._c_dq_rate_max = float(ex_msg.signal("c_dq_rate").maximum)
        self._sync_id = protocol.message(SYNC_FD if fd else SYNC).frame_id
        self.ports: dict[int, LegPort] = {}
        self._feedback: dict[int, LegPort] = {}
        self._feedback_all: dict[int, tuple[int, list[LegPort]]] = {}  # fid -> (leg, ports)
        self._exchange: dict[int, tuple[int, list[LegPort]]] = {}  # frame id -> (leg, ports)
        self._commands_seen: dict[int, set[int]] = {}
        fb_pattern = FEEDBACK_FD if fd else FEEDBACK
        ex_pattern = UNIT if fd else EXCHANGE
        for leg, unit in sorted(units.items()):
            if not 1 <= leg <= leg_count:
                raise ConfigError(f"legs: value {leg} outside 1 .. {leg_count}")
            prev_leg, next_leg = neighbours(leg, leg_count)
            port = LegPort(leg, unit, tuple(row[leg - 1] for row in desired), prev_leg, next_leg)
            self.ports[leg] = port
            if unit.needs_all_feedback:
                port.desired_all = tuple(tuple(row) for row in desired)
                for other in range(1, leg_count + 1):
                    fid = protocol.message(fb_pattern.format(leg=other)).frame_id
                    self._feedback_all.setdefault(fid, (other, []))[1].append(port)
            else:
                self._feedback[protocol.message(fb_pattern.format(leg=leg)).frame_id] = port
            for nb in (prev_leg, next_leg):
                fid = protocol.message(ex_pattern.format(leg=nb)).frame_id
                self._exchange.setdefault(fid, (nb, []))[1].append(port)
        self._command_watch = [p for p in self.ports.values() if p.desired_all is not None]
        # remote legs' command frames (another process hosts them): the master waits for them
        self._command_ids = {
            protocol.message((UNIT if fd else COMMAND).format(leg=leg)).frame_id: leg
            for leg in range(1, leg_count + 1)
        }
        self.leg_count = leg_count
        self._nmt_id = protocol.message(NMT).frame_id
        self.started = False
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
        # it sent); it waits for the other legs' commands and every node's heartbeat.
        ids = {self._nmt_id, *self._feedback, *self._feedback_all, *self._exchange}
        if not sync_master:
            ids.add(self._sync_id)
        else:
            ids |= {fid for fid, leg in self._command_ids.items() if leg not in self.ports}
            ids |= set(self._heartbeats)
        if self._command_watch:
            ids |= set(self._command_ids)  # every leg's command, for needs_all_feedback units
        self._listened = frozenset(ids)

    # --- bus plumbing ------------------------------------------------------------------------
    def can_filters(self) -> list[dict[str, int]]:
        """Kernel filters: NMT, own feedback (every leg's for a ``needs_all_feedback`` unit),
        neighbours' exchange; SYNC (not the master); the other legs' commands and the
        heartbeats (the master).

        The node's bus must receive its own frames (``receive_own_messages=True``): a unit's
        exchange reaches a neighbour hosted in the same process through the bus, like any other.
        """
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._listened)]

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = max(self.cycle, 0) * self.period_s
        self.bus.send(msg)

    # --- start-up handshake ------------------------------------------------------------------
    def start_network(self) -> None:
        """Master: NMT 'start all nodes' (repeat it until :meth:`network_ready`); the master's
        own units answer like every other node."""
        if not self.sync_master:
            raise ConfigError("start_network: this controller node is not the SYNC master")
        self._send(self.protocol.encode(NMT, {"command": NMT_START, "node_id": 0}))
        self._announce()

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

    # --- SYNC master -------------------------------------------------------------------------
    def send_sync(self, cycle: int) -> None:
        if not self.sync_master:
            raise ConfigError("send_sync: this controller node is not the SYNC master")
        self._commands_seen.setdefault(cycle, set())
        for old in [c for c in self._commands_seen if c < cycle - 2]:
            del self._commands_seen[old]  # bounded memory on a long realtime run
        self._on_sync(cycle)  # our own frames are not looped back to us
        self._send(self.protocol.encode_sync(cycle, fd=self.fd))

    def cycle_complete(self, cycle: int) -> bool:
        """True once every leg's command of ``cycle`` was sent or seen on the bus."""
        return len(self._commands_seen.get(cycle, ())) == self.leg_count

    # --- receiving ---------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """React to one received frame; a bad or unexpected frame is counted, never raised."""
        fid = msg.arbitration_id
        if fid not in self._listened:
            self.unexpected += 1
            return
        result = self.decoder.decode(msg)
        if not isinstance(result, Decoded):
            self.rejections[result.reason.value] += 1
            if len(self.rejected) < 1000:
                self.rejected.append(str(result))
            return
        port = self._feedback.get(fid)  # the hot path first: feedback, then exchange
        if port is not None:
            self._on_feedback(port, result)
            return
        ex = self._exchange.get(fid)
        if ex is not None:
            nb, ports = ex
            values = result.values
            value = Exchange(float(values["c_dq"]), float(values["c_dq_rate"]))
            cycle = self._cycle_of(int(result.counter or 0))
            for p in ports:
                p.store(nb, cycle, value)
                if not self.fd:
                    self._try_finish(p)
            if not self.fd:
                return  # classical EXCHANGE frames carry no command
        if fid == self._sync_id:
            if not self.sync_master:
                self._on_sync(int(result.values["cycle_counter"]))
            return
        if fid == self._nmt_id:
            if not self.sync_master and result.values["command"] == NMT_START:
                self._announce()
            return
        node = self._heartbeats.get(fid)
        if node is not None:
            if result.values["state"] == NMT_OPERATIONAL:
                self.present.add(node)
            return
        watched = self._feedback_all.get(fid)
        if watched is not None:
            for p in watched[1]:
                self._on_any_feedback(p, watched[0], result)
            return
        leg = self._command_ids.get(fid)
        if leg is not None and self.sync_master and result.counter is not None:
            self._note_command(leg, int(result.counter))
        if leg is not None and self._command_watch and result.counter is not None:
            commanded = (self._cycle_of(int(result.counter)), float(result.values["force_n"]))
            for p in self._command_watch:
                p.commands[leg] = commanded

    def _on_sync(self, cycle: int) -> None:
        previous = self.cycle
        if previous >= 0:
            for port in self.ports.values():
                if port.done_cycle != previous:
                    port.stats.cycles_missed += 1  # no command for it: the drive holds the last
        self.cycle = cycle

    def _cycle_of(self, counter: int) -> int:
        """The latest cycle <= the current one whose alive counter is ``counter``."""
        return self.cycle - ((self.cycle - counter) % 16)

    def _note_command(self, leg: int, counter: int) -> None:
        for cycle in (self.cycle, self.cycle - 1):
            if cycle >= 0 and cycle % 16 == counter and cycle in self._commands_seen:
                self._commands_seen[cycle].add(leg)
                return

    def _on_feedback(self, port: LegPort, fb: Decoded) -> None:
        k = self.cycle
        if k < 0 or fb.counter != k % 16 or port.prepared_cycle == k or k >= len(port.desired):
            port.stats.feedback_missing += 1  # not for the current cycle: not used
            return
        measurement = Measurement(float(fb.values["position_m"]), float(fb.values["velocity_m_s"]))
        self._prepare_and_send(port, measurement)

    def _on_any_feedback(self, port: LegPort, leg: int, fb: Decoded) -> None:
        """A ``needs_all_feedback`` port: keep leg ``leg``'s measurement of this cycle; prepare
        once every leg's is in."""
        k = self.cycle
        if k < 0 or fb.counter != k % 16 or port.prepared_cycle == k or k >= len(port.desired):
            if leg == port.leg:
                port.stats.feedback_missing += 1  # not for the current cycle: not used
            return
        if port.observed_cycle != k:
            port.observed = {}
            port.observed_cycle = k
        port.observed[leg] = Measurement(
            float(fb.values["position_m"]), float(fb.values["velocity_m_s"])
        )
        if len(port.observed) == self.leg_count:
            self._prepare_observed(port)

    def _prepare_observed(self, port: LegPort) -> None:
        """Hand a ``needs_all_feedback`` unit the other legs' values, then prepare and send."""
        k = self.cycle
        if port.desired_all is None:  # pragma: no cover - set for every such port
            raise ConfigError(f"leg {port.leg}: port has no desired table for all legs")
        row = port.desired_all[k]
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

    def _prepare_and_send(self, port: LegPort, measurement: Measurement) -> None:
        k = self.cycle
        ex = port.unit.prepare(k * self.period_s, measurement, port.desired[k])
        port.prepared_cycle = k
        c_dq = self._clip(ex.c_dq, self._c_dq_max, port, "exchange")
        c_dq_rate = self._clip(ex.c_dq_dot, self._c_dq_rate_max, port, "exchange")
        if self.fd:
            prev, ok_p = port.neighbour(port.prev_leg, k - 1)
            nxt, ok_n = port.neighbour(port.next_leg, k - 1)
            if k > 0 and not (ok_p and ok_n):
                port.stats.neighbour_stale += 1
            force = self._finish(port, prev, nxt)
            self._send(
                self.protocol.encode_unit_frame(
                    port.leg,
                    force_n=force,
                    controlword=CONTROLWORD_ENABLE_OPERATION,
                    mode=MODE_CST,
                    c_dq=c_dq,
                    c_dq_rate=c_dq_rate,
                    counter=k % 16,
                )
            )
            self._command_sent(port, force)
        else:
            self._send(
                self.protocol.encode_exchange(
                    port.leg, c_dq=c_dq, c_dq_rate=c_dq_rate, counter=k % 16
                )
            )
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
        force = self._finish(port, prev, nxt)
        self._send(
            self.protocol.encode_command(
                port.leg,
                force_n=force,
                controlword=CONTROLWORD_ENABLE_OPERATION,
                mode=MODE_CST,
                counter=k % 16,
            )
        )
        self._command_sent(port, force)

    def _finish(self, port: LegPort, prev: Exchange, nxt: Exchange) -> float:
        force = port.unit.update(prev, nxt)
        port.done_cycle = self.cycle
        return self._clip(force, self.force_limit_n, port, "force")

    def _command_sent(self, port: LegPort, force: float) -> None:
        if self.sync_master:
            self._commands_seen.setdefault(self.cycle, set()).add(port.leg)
        if self.on_command is not None:
            self.on_command(self.cycle, port.leg, force, port.unit)

    @staticmethod
    def _clip(value: float, limit: float, port: LegPort, what: str) -> float:
        if math.fabs(value) <= limit:
            return value
        if what == "force":
            port.stats.force_saturated += 1
        else:
            port.stats.exchange_saturated += 1
        return math.copysign(limit, value)

    def on_deadline(self) -> None:
        """The cycle's traffic is over (lock-step quiescence, or a timeout): units still
        waiting for a neighbour compute with the values they hold; a unit without its own
        feedback sends nothing (the drive holds its last command)."""
        k = self.cycle
        for port in self.ports.values():
            if (
                port.prepared_cycle != k
                and port.desired_all is not None
                and 0 <= k < len(port.desired)
                and port.observed_cycle == k
                and port.leg in port.observed
            ):
                self._prepare_observed(port)  # own feedback in, another leg's missing
            if port.prepared_cycle != k:
                if k >= 0:
                    port.stats.feedback_missing += 1
                continue
            if not self.fd:
                self._try_finish(port, deadline=True)
