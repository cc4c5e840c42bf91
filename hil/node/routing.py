"""The per-cycle routing of a controller node: each frame of the cycle to the leg ports that
may see it.

Every leg unit sees only its own drive's feedback and its neighbours' exchange *as decoded
from the bus*: a :class:`LegPort` holds one unit, its own column of the desired trajectory and
the neighbour values it received; no port can reach another's. Exchanges are matched to the
cycle by their alive counter (``cycle mod 16``), so interleaving of senders never changes what
a unit computes.

A unit whose class has ``needs_all_feedback`` (A-S control: its regressor needs the whole
platform's state) also gets every other leg's FEEDBACK frame of the cycle: its port keeps the
cycle's measurements and, once all are in (or at the deadline), the command path
(:mod:`hil.node.commands`) hands them to the unit. Other units are unaffected.

:class:`Router` holds the cycle number, the routing tables (frame id -> ports) and the
handlers of the cycle's frames: own feedback (the drive's statusword to its
:class:`hil.node.drive.Drive`, the measurement to the supervisor's feedback checks, then the
command path), neighbours' exchange, other legs' feedback and commands; at the SYNC the
cycle's close (commands missed, the supervisor's per-cycle evaluation) and at the deadline the
units still waiting.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can

from hil.controllers.base import Desired, Exchange, LegUnit, Measurement
from hil.node.drive import Drive
from hil.node.joint_window import DesiredRows, LegColumn
from hil.node.lifecycle import Phase
from hil.node.setup import NodeSetup
from hil.protocol.codec import (
    COMMAND,
    EXCHANGE,
    FEEDBACK,
    FEEDBACK_FD,
    UNIT,
    Decoded,
    Decoder,
    Protocol,
)
from hil.protocol.fastpath import Receiver
from hil.protocol.layout import COUNTER_SIGNAL

if TYPE_CHECKING:
    from hil.node.commands import Commander
    from hil.node.supervisor import Supervisor

_INACTIVE, _ACTIVE = Phase.INACTIVE, Phase.ACTIVE
_NO_EXCHANGE = Exchange(0.0, 0.0)  # a neighbour never heard from (immutable, shared)
_FEEDBACK_ORDER = (COUNTER_SIGNAL, "status", "position_m", "velocity_m_s")
_EXCHANGE_ORDER = (COUNTER_SIGNAL, "c_dq", "c_dq_rate")
_UNIT_ORDER = (*_EXCHANGE_ORDER, "force_n")
Handler = Callable[[Any, tuple[Any, ...]], None]
HotFrame = tuple[Receiver, Handler, Any]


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
    drive: Drive  # this leg's drive: the state its last feedback reported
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


Listeners = tuple[int, list[LegPort]]  # (the sending leg, the ports that receive it)


@dataclass
class Routes:
    """Frame id -> who receives it, for one node's ports (built by :func:`routes`)."""

    feedback: dict[int, LegPort]  # a port's own FEEDBACK
    feedback_all: dict[int, Listeners]  # every leg's FEEDBACK, for needs_all_feedback ports
    exchange: dict[int, Listeners]  # a neighbour's EXCHANGE (classical) or UNIT (fd)
    other_feedback: dict[int, int]  # the FEEDBACK of a leg another node hosts -> leg
    commands: dict[int, int]  # every leg's COMMAND (classical) or UNIT (fd) -> leg


def routes(ports: Mapping[int, LegPort], protocol: Protocol, *, fd: bool, leg_count: int) -> Routes:
    fb_pattern = FEEDBACK_FD if fd else FEEDBACK
    ex_pattern = UNIT if fd else EXCHANGE

    def fid(pattern: str, leg: int) -> int:
        return protocol.message(pattern.format(leg=leg)).frame_id

    r = Routes({}, {}, {}, {}, {})
    for leg, port in ports.items():
        if port.desired_all is not None:
            for other in range(1, leg_count + 1):
                r.feedback_all.setdefault(fid(fb_pattern, other), (other, []))[1].append(port)
        else:
            r.feedback[fid(fb_pattern, leg)] = port
        for nb in (port.prev_leg, port.next_leg):
            r.exchange.setdefault(fid(ex_pattern, nb), (nb, []))[1].append(port)
    if not r.feedback_all:
        watched = (leg for leg in range(1, leg_count + 1) if leg not in ports)
        r.other_feedback = {fid(fb_pattern, leg): leg for leg in watched}
    r.commands = {fid(UNIT if fd else COMMAND, leg): leg for leg in range(1, leg_count + 1)}
    return r


class Router:
    """The cycle number and the handlers that route the cycle's frames to the ports."""

    def __init__(
        self,
        setup: NodeSetup,
        ports: dict[int, LegPort],
        table: Routes,
        commander: Commander,
        supervisor: Supervisor,
        drives: Mapping[int, Drive],
        commands_seen: dict[int, set[int]],
    ) -> None:
        self.cycle = -1
        self.ports = ports
        self.routes = table
        self.fd = setup.fd
        self.sync_master = setup.sync_master
        self.supervisor = supervisor
        self.commander = commander
        self._drives = drives
        self._command_ids = table.commands
        self._commands_seen = commands_seen
        self._command_watch = [p for p in ports.values() if p.desired_all is not None]
        self.leg_count = len(drives)
        # the command path's entry points, bound once (one lookup per frame, as a method)
        self._prepare_and_send = commander.prepare_and_send
        self._try_finish = commander.try_finish
        self._dispatch = commander.dispatch

    def hot_frames(
        self, decoder: Decoder
    ) -> tuple[dict[int, HotFrame], dict[int, tuple[str, ...]]]:
        """The hot path (``ControllerNode.handle``): a unit's own feedback and its neighbours'
        exchange frames, decoded by the decoder's compiled receivers straight into the values
        the handler takes (frame id -> (receiver, handler, its first argument)); any frame
        that is not the common good one goes through ``decode()`` (then the handler gets the
        values in the order given per frame id)."""
        hot: dict[int, HotFrame] = {}
        order: dict[int, tuple[str, ...]] = {}

        def add(fid: int, names: tuple[str, ...], handler: Handler, target: Any) -> None:
            layout = decoder.protocol.by_id(fid)
            receive: Receiver = _never
            if layout is not None and layout.is_e2e:  # (the contract has E2E on every one)
                receive = decoder.receiver(layout.name, names)
            hot[fid] = (receive, handler, target)
            order[fid] = names

        table = self.routes
        for fid, port in table.feedback.items():
            add(fid, _FEEDBACK_ORDER, self.on_feedback, port)
        for fid, (nb, listeners) in table.exchange.items():
            entry = (nb, listeners, table.commands[fid] if self.fd else 0)
            add(fid, _UNIT_ORDER if self.fd else _EXCHANGE_ORDER, self.on_exchange, entry)
        return hot, order

    # --- the cycle -------------------------------------------------------------------------------
    def on_sync(self, cycle: int) -> None:
        """Cycle ``cycle`` begins: the previous one closes (a port that sent no command
        missed it: its drive holds the last one), the supervisor evaluates it."""
        previous = self.cycle
        if previous >= 0:
            for port in self.ports.values():
                if port.done_cycle != previous:
                    port.stats.cycles_missed += 1
        self.cycle = cycle
        self.supervisor.on_sync(previous, cycle)

    def begin(self, cycle: int) -> None:
        """Master: cycle ``cycle`` begins (its commands are counted from here)."""
        seen = self._commands_seen
        seen.setdefault(cycle, set())
        for old in [c for c in seen if c < cycle - 2]:
            del seen[old]  # bounded memory on a long realtime run
        self.on_sync(cycle)  # our own frames are not looped back to us

    def cycle_complete(self, cycle: int) -> bool:
        """True once every leg's command of ``cycle`` was sent or seen on the bus."""
        return len(self._commands_seen.get(cycle, ())) == self.leg_count

    def cycle_of(self, counter: int) -> int:
        """The latest cycle <= the current one whose alive counter is ``counter``."""
        return self.cycle - ((self.cycle - counter) % 16)

    def note_command(self, leg: int, counter: int) -> None:
        """Master: leg ``leg``'s command with alive counter ``counter`` is on the bus."""
        seen = self._commands_seen
        cycle = self.cycle
        if cycle >= 0 and cycle % 16 == counter and cycle in seen:
            seen[cycle].add(leg)
            return
        cycle -= 1
        if cycle >= 0 and cycle % 16 == counter and cycle in seen:
            seen[cycle].add(leg)

    # --- the hot frames (compiled receivers: values in the handler's order) ----------------------
    def on_feedback(self, port: LegPort, values: tuple[Any, ...]) -> None:
        """A unit's own FEEDBACK frame: (alive counter, status, position, velocity)."""
        k = self.cycle
        if port.prepared_cycle == k:
            port.stats.feedback_missing += 1  # a second frame for this cycle: not used
            return
        counter, status, q_m, q_dot_m_s = values
        if k < 0 or counter != k % 16 or port.fed_cycle == k:
            self.accept_feedback(port, counter, status, q_m, q_dot_m_s)  # counts a late one
            port.stats.feedback_missing += 1
            return
        # accept_feedback(), the common case inline: this cycle's first valid feedback
        port.fed_cycle = k
        state = port.drive.status(status)
        m = port.measurement = Measurement(float(q_m), float(q_dot_m_s))
        sup = self.supervisor
        sup.feedback(k, port, m, state)  # the checks whose reaction comes before the command
        if sup.phase is _ACTIVE:  # the common case of dispatch()
            self._prepare_and_send(port, m, k)
        else:
            self._dispatch(port, m, k)

    def accept_feedback(
        self, port: LegPort, counter: int, status: int, q_m: float, q_dot_m_s: float
    ) -> Measurement | None:
        """Own feedback of the current cycle: the drive's state, the measurement and the
        supervisor's feedback checks. ``None`` if it is not this cycle's (late: counted) or
        a second one."""
        k = self.cycle
        if k < 0 or counter != k % 16:
            port.late_cycle = k
            port.stats.feedback_late += 1
            if port.fed_cycle != k:  # too late to control with, but the drive state is news
                port.drive.status(status)
            return None
        if port.fed_cycle == k:
            return None
        port.fed_cycle = k
        state = port.drive.status(status)
        m = port.measurement = Measurement(float(q_m), float(q_dot_m_s))
        self.supervisor.feedback(k, port, m, state)
        return m

    def on_exchange(self, entry: tuple[int, list[LegPort], int], values: tuple[Any, ...]) -> None:
        """A neighbour's EXCHANGE (classical) or UNIT frame (fd: it also carries the leg's
        command, which the master counts for the cycle and ``needs_all_feedback`` units see)."""
        nb, ports, leg = entry
        counter = int(values[0])
        value = Exchange(float(values[1]), float(values[2]))
        cycle = self.cycle - ((self.cycle - counter) % 16)  # cycle_of(), inline
        if not self.fd:
            k = self.cycle
            for p in ports:
                p.store(nb, cycle, value)
                self._try_finish(p, k)
            return  # classical EXCHANGE frames carry no command
        for p in ports:
            p.store(nb, cycle, value)
        if self.sync_master:
            self.note_command(leg, counter)
        if self._command_watch:
            commanded = (cycle, float(values[3]))
            for p in self._command_watch:
                p.commands[leg] = commanded

    # --- the other frames (decoded) -------------------------------------------------------------
    def route(self, fid: int, result: Decoded) -> None:
        """A decoded frame the network part does not take: another leg's feedback or
        command."""
        table = self.routes
        watched = table.feedback_all.get(fid)
        if watched is not None:
            leg = watched[0]
            if leg not in self.ports:
                self._watch_state(leg, result)
            for p in watched[1]:
                self._on_any_feedback(p, leg, result)
            return
        other = table.other_feedback.get(fid)
        if other is not None:
            self._watch_state(other, result)
            return
        sender = self._command_ids.get(fid)
        if sender is None or result.counter is None:
            return
        if self.sync_master:
            self.note_command(sender, int(result.counter))
        if self._command_watch:
            commanded = (self.cycle_of(int(result.counter)), float(result.values["force_n"]))
            for p in self._command_watch:
                p.commands[sender] = commanded

    def _watch_state(self, leg: int, fb: Decoded) -> None:
        """A drive another node commands: its state is kept (the master ends the run on it);
        the supervisor stops this node too if it leaves operation enabled."""
        drive = self._drives[leg]
        previous = drive.state
        drive.status(int(fb.values["status"]))
        self.supervisor.watched(self.cycle, drive, previous)

    def _on_any_feedback(self, port: LegPort, leg: int, fb: Decoded) -> None:
        """A ``needs_all_feedback`` port: keep leg ``leg``'s measurement of this cycle; prepare
        once every leg's is in."""
        k = self.cycle
        if leg == port.leg:
            if port.prepared_cycle == k:
                port.stats.feedback_missing += 1
                return
            values = fb.values
            m = self.accept_feedback(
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
        if not self.supervisor.runs_law:
            if leg == port.leg:
                self._dispatch(port, port.observed[leg], k)
            return
        if len(port.observed) == self.leg_count:
            self.commander.prepare_observed(port, k)

    # --- the deadline ----------------------------------------------------------------------------
    def on_deadline(self) -> None:
        """The cycle's traffic is over: units still waiting for a neighbour compute with the
        values they hold; a unit without its own feedback sends nothing (the drive holds its
        last command); before activation the drives whose feedback came get their handshake
        controlword."""
        k = self.cycle
        if k < 0:
            return
        commander = self.commander
        sup = self.supervisor
        if sup.phase is _INACTIVE or not sup.runs_law:
            for port in self.ports.values():
                if port.fed_cycle == k and port.done_cycle != k:
                    commander.send_passive(port, k)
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
                commander.prepare_observed(port, k)  # own feedback in, another leg's missing
            if port.prepared_cycle != k:
                port.stats.feedback_missing += 1
                continue
            if not self.fd:
                commander.try_finish(port, k, deadline=True)
