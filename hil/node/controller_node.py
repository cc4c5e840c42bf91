"""The controller node: some (or all) of the six leg units, and optionally the SYNC master.

It is made of the parts a CANopen master has (as python ``canopen`` is: the network owns the
bus, the NMT master, the SYNC producer and each node's CiA 402 state machine are separate
objects); :class:`ControllerNode` composes them and is what the runners use:

* :class:`hil.node.network.Network` -- the bus, NMT start/stop, heartbeat presence, SYNC;
* :class:`hil.node.drive.Drive`, one per leg -- the state its statusword reports, the enable
  handshake, its EMCY;
* :class:`hil.node.routing.Router` -- the cycle and the routing of its feedback and exchange
  frames to the leg ports (:class:`hil.node.routing.LegPort`, one unit each, which sees only
  its own feedback and its neighbours' exchange);
* :class:`hil.node.commands.Commander` -- what each leg sends: the law's force (eq. 18) or
  force 0 with the passive controlword;
* :class:`hil.node.supervisor.Supervisor` -- the only one that asks the monitor
  (:mod:`hil.node.monitor`) and changes the lifecycle (:mod:`hil.node.lifecycle`) and the
  safe stop (:mod:`hil.node.safe_stop`): once per cycle for the cycle's observations, in the
  frame only where the reaction must come before this cycle's commands.

Lifecycle: the node starts INACTIVE and runs the CiA 402 enable handshake over the command
frames (force 0): each drive is brought to *switched on*; only when every drive of the node is
switched on does the node send *enable operation* to all of them at once, so they reach
operation enabled at the same SYNC and no leg is ever left enabled with a zero force. At the
cycle where every drive reports operation enabled the node goes ACTIVE and the trajectory
starts (its index is the cycle minus that activation cycle). A trip with reaction
``safe_stop`` starts the safe stop (STOPPING), ``quick_stop`` sends quick stop at once; when
the drives report braked the node is in FAULT (after a trip) or INACTIVE (normal end of run,
which also runs the safe stop) and ``finished`` is True.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from operator import attrgetter
from typing import Any

import can

from hil.bounded_log import BoundedLog
from hil.controllers.base import Desired, LegUnit
from hil.errors import ConfigError
from hil.node.commands import Commander, CycleHook
from hil.node.drive import MODE_CST, Drive
from hil.node.joint_window import DesiredRows, TabledRows
from hil.node.monitor import Monitor
from hil.node.network import NMT_OPERATIONAL, NMT_START, NMT_STOP, Network
from hil.node.routing import LegPort, PortStats, Router, Routes, neighbours, routes
from hil.node.safe_stop import load_config
from hil.node.setup import NodeSetup
from hil.node.supervisor import Supervisor
from hil.protocol.cia402 import State
from hil.protocol.codec import COMMAND, EMCY, UNIT, Decoded, Protocol

__all__ = [
    "MODE_CST",
    "NMT_OPERATIONAL",
    "NMT_START",
    "NMT_STOP",
    "ControllerNode",
    "CycleHook",
    "LegPort",
    "PortStats",
    "neighbours",
]


def _force_limit(protocol: Protocol, fd: bool, force_limit_n: float) -> float:
    """The drives' force limit, within the command frame's force_n range."""
    force_sig = protocol.message((UNIT if fd else COMMAND).format(leg=1)).signal("force_n")
    return min(force_limit_n, float(force_sig.maximum), -float(force_sig.minimum))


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
        self.protocol = protocol
        self.decoder = protocol.decoder()
        self.fd, self.period_s = fd, period_s
        self.sync_master, self.leg_count = sync_master, leg_count
        setup = NodeSetup(protocol, self.decoder, fd, period_s, sync_master, leg_count)
        self.rejected: BoundedLog[str] = BoundedLog()  # details; counts in ``rejections``
        self.rejections: Counter[str] = Counter()
        self.own_echoes = 0
        self.emcy_received: BoundedLog[dict[str, int]] = BoundedLog()
        self.force_limit_n = _force_limit(protocol, fd, force_limit_n)
        # by trajectory step (hil.node.joint_window: evaluated in blocks as the run reaches them)
        self.desired_rows = desired if isinstance(desired, DesiredRows) else TabledRows(desired)
        self.steps = len(self.desired_rows)  # trajectory length, cycles
        self.drives = {leg: Drive(leg) for leg in range(1, leg_count + 1)}
        self.ports = self._make_ports(units)
        self.network = Network(bus, setup, self.ports)
        self.supervisor = self._make_supervisor(setup, monitor, safe_stop, stroke_m, stop_at_end)
        self._compose(setup, on_command)

    def _compose(self, setup: NodeSetup, on_command: CycleHook | None) -> None:
        """The command path and the router, and what the node listens to."""
        commands_seen: dict[int, set[int]] = {}  # master: cycle -> legs whose command is out
        self.commander = Commander(
            setup,
            self.ports,
            self.supervisor,
            self.network.send,
            force_limit_n=self.force_limit_n,
            desired_rows=self.desired_rows,
            commands_seen=commands_seen,
            on_command=on_command,
        )
        table = routes(self.ports, self.protocol, fd=self.fd, leg_count=self.leg_count)
        self.router = Router(
            setup, self.ports, table, self.commander, self.supervisor, self.drives, commands_seen
        )
        self._emcy_ids = {
            self.protocol.message(EMCY.format(leg=leg)).frame_id: leg for leg in self.drives
        }
        self._listened = self._subscriptions(table)
        self._hot, self._hot_order = self.router.hot_frames(self.decoder)

    def _make_ports(self, units: Mapping[int, LegUnit]) -> dict[int, LegPort]:
        ports: dict[int, LegPort] = {}
        for leg, unit in sorted(units.items()):
            if not 1 <= leg <= self.leg_count:
                raise ConfigError(f"legs: value {leg} outside 1 .. {self.leg_count}")
            prev_leg, next_leg = neighbours(leg, self.leg_count)
            column = self.desired_rows.column(leg)
            port = LegPort(leg, unit, column, prev_leg, next_leg, self.drives[leg])
            if unit.needs_all_feedback:
                port.desired_all = self.desired_rows
            ports[leg] = port
        return ports

    def _make_supervisor(
        self,
        setup: NodeSetup,
        monitor: Mapping[str, Any] | None,
        safe_stop: Mapping[str, Any] | None,
        stroke_m: tuple[float, float],
        stop_at_end: bool,
    ) -> Supervisor:
        checks = Monitor(
            monitor,
            legs=tuple(sorted(self.ports)),
            period_s=self.period_s,
            stroke_m=stroke_m,
            force_limit_n=self.force_limit_n,
        )
        name = "controller" + (" (SYNC master)" if self.sync_master else "")
        return Supervisor(
            f"{name} legs {sorted(self.ports)}",
            setup,
            checks,
            load_config(safe_stop),
            ports=self.ports,
            drives=self.drives,
            desired_rows=self.desired_rows,
            stop_at_end=stop_at_end,
        )

    def _subscriptions(self, table: Routes) -> frozenset[int]:
        """What this node listens to (kernel filters and the check in handle()). The master
        neither needs its own SYNC back nor the commands of the legs it hosts (it knows what
        it sent); it waits for the other legs' commands and every node's heartbeat. Every
        node listens to every drive's EMCY: a drive fault anywhere stops the platform."""
        ids = self.network.subscriptions(self.ports, table.commands)
        ids |= {*table.feedback, *table.feedback_all, *table.other_feedback, *table.exchange}
        ids |= set(self._emcy_ids)
        if self.router._command_watch:
            ids |= set(table.commands)  # every leg's command, for needs_all_feedback units
        return frozenset(ids)

    # --- the parts' state, as the runners read it ------------------------------------------------
    cycle = property(attrgetter("router.cycle"), doc="The current cycle (-1: none yet).")
    lifecycle = property(attrgetter("supervisor.lifecycle"))
    phase = property(attrgetter("supervisor.phase"))
    monitor = property(attrgetter("supervisor.monitor"))
    finished = property(attrgetter("supervisor.finished"), doc="The stop is complete.")
    stop_phase = property(attrgetter("supervisor.stop_phase"))
    stop_reason = property(attrgetter("supervisor.stop_reason"))
    stop_log = property(attrgetter("supervisor.stop_log"), doc="(cycle, stop phase entered)")
    stop_config = property(attrgetter("supervisor.stop_config"))
    stop_at_end = property(attrgetter("supervisor.stop_at_end"))
    ramp = property(attrgetter("supervisor.ramp"))
    on_command = property(attrgetter("commander.on_command"))
    started = property(attrgetter("network.started"))
    stopped = property(attrgetter("network.stopped"), doc="NMT stop received (not the master).")
    present = property(attrgetter("network.present"), doc="Nodes whose heartbeat answered.")
    expected_nodes = property(attrgetter("network.expected_nodes"))
    sync_frame_id = property(attrgetter("network.sync_id"))
    _exchange = property(attrgetter("router.routes.exchange"), doc="fid -> (leg, ports)")
    _feedback_all = property(attrgetter("router.routes.feedback_all"), doc="fid -> (leg, ports)")

    @property
    def bus(self) -> can.BusABC:
        return self.network.bus

    @bus.setter
    def bus(self, bus: can.BusABC) -> None:
        self.network.bus = bus

    @property
    def watched_states(self) -> dict[int, State | None]:
        """Every drive's state as its last feedback reported (None: none yet)."""
        return {leg: d.state for leg, d in self.drives.items()}

    @property
    def unexpected(self) -> int:
        """Frames on identifiers this node does not listen to (not its own echoes)."""
        return self.rejections["not_subscribed"]

    @property
    def max_cycles(self) -> int:
        """Upper bound of the SYNC cycles of a run: enable handshake, trajectory, stop."""
        return self.supervisor.max_cycles(self.steps)

    def _send(self, msg: can.Message) -> None:
        """Send ``msg`` as a frame of the current cycle (through the network part)."""
        self.network.send(msg, self.router.cycle)

    def step_of(self, cycle: int) -> int | None:
        """Trajectory step of ``cycle`` (None before activation)."""
        active = self.supervisor.active_cycle
        return None if active is None else cycle - active

    def transitions(self) -> list[dict[str, object]]:
        return self.supervisor.lifecycle.as_records()

    # --- bus plumbing, NMT -----------------------------------------------------------------------
    def can_filters(self) -> list[dict[str, int]]:
        """Kernel filters: NMT, own feedback (every leg's for a ``needs_all_feedback`` unit),
        neighbours' exchange, every drive's EMCY; SYNC (not the master); the other legs'
        commands and the heartbeats (the master).

        The node's bus must receive its own frames (``receive_own_messages=True``): a unit's
        exchange reaches a neighbour hosted in the same process through the bus, like any other.
        """
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._listened)]

    def start_network(self) -> None:
        """Master: NMT 'start all nodes' (repeat it until :meth:`network_ready`); the master's
        own units answer like every other node."""
        if not self.sync_master:
            raise ConfigError("start_network: this controller node is not the SYNC master")
        self.network.start(self.router.cycle)

    def stop_network(self) -> None:
        """Master, after the run: NMT 'stop all nodes' (the emulator and the other controller
        processes end their loops on it)."""
        self.network.stop(self.router.cycle)

    def network_ready(self) -> bool:
        return self.network.ready()

    def missing_nodes(self) -> list[str]:
        return self.network.missing()

    # --- the cycle -------------------------------------------------------------------------------
    def send_sync(self, cycle: int) -> None:
        """Master: begin cycle ``cycle`` and send its SYNC."""
        self.begin_cycle(cycle)
        self.network.send_sync(cycle)

    def begin_cycle(self, cycle: int) -> None:
        """Master: cycle ``cycle`` begins, its SYNC sent by :meth:`send_sync` or by the kernel
        (:mod:`hil.bus.kernel_sync`: the master then starts each cycle on its SYNC received)."""
        if not self.sync_master:
            raise ConfigError("send_sync: this controller node is not the SYNC master")
        self.router.begin(cycle)

    def cycle_complete(self, cycle: int) -> bool:
        """True once every leg's command of ``cycle`` was sent or seen on the bus."""
        return self.router.cycle_complete(cycle)

    def note_overrun(self, cycle: int, missed: int) -> None:
        """Realtime master: a SYNC came ``missed`` periods late (counted by the monitor)."""
        self.supervisor.note_overrun(missed)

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
        self._route(fid, result)

    def _route(self, fid: int, result: Decoded) -> None:
        """A decoded frame that is not a hot one: the network's, an EMCY, or the router's."""
        network = self.network
        if fid == network.sync_id:
            if not self.sync_master:
                counter = int(result.values["cycle_counter"])
                cycle = network.sync_cycle(
                    counter, self.router.cycle, self.rejections, self.rejected
                )
                if cycle is not None:
                    self.router.on_sync(cycle)
            return
        if fid == network.nmt_id:
            network.on_nmt(result.values, self.router.cycle)
            return
        emcy_leg = self._emcy_ids.get(fid)
        if emcy_leg is not None:
            values = {k: int(v) for k, v in result.values.items()}
            values["leg"] = emcy_leg
            values["cycle"] = self.router.cycle
            self.emcy_received.append(values)
            self.drives[emcy_leg].on_emcy(values)
            return
        node = network.heartbeats.get(fid)
        if node is not None:
            network.on_heartbeat(node, result.values)
            return
        self.router.route(fid, result)

    def in_slack(self, until: float) -> None:
        """Slack work (a realtime master once the cycle's commands are out; a lock-step loop
        between two cycles, ``until`` infinite): the desired trajectory's next block computed
        ahead (:mod:`hil.node.joint_window`), in pieces, as far as they fit before ``until``
        (``time.monotonic()``); what is left is computed when its first step comes."""
        active = self.supervisor.active_cycle
        step = -1 if active is None else self.router.cycle - active  # before activation: 0
        if step < self.steps:
            self.desired_rows.prefetch(step, until)

    def on_deadline(self) -> None:
        """The cycle's traffic is over (lock-step quiescence, or a timeout): see
        :meth:`hil.node.routing.Router.on_deadline`."""
        self.router.on_deadline()
