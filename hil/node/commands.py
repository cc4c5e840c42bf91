"""The command path of a controller node: what each leg sends in a cycle.

Per cycle k, as the bus carries it (the schedule of the profile):

* **classical** profile: SYNC k -> FEEDBACK_i -> leg unit i publishes EXCHANGE_i (its
  ``c_i dq_i`` and derivative, eq. 9) -> once both neighbours' EXCHANGE of cycle k are in,
  COMMAND_i (the force of eq. 18);
* **fd** profile: SYNC_FD k -> FEEDBACK_FD_i -> leg unit i sends one UNIT_i frame carrying its
  force and its exchange values; the force uses the neighbours' exchange of cycle k-1 (the
  UNIT frames of the previous cycle): merging the two frames is what fits 1 kHz in 70 % of a
  1/5 Mbit/s CAN FD bus (see README "Bus load"), at the price of one period of delay on the
  neighbours' terms.

What a leg sends follows the supervisor (:mod:`hil.node.supervisor`): while the law drives
the legs (:attr:`Supervisor.runs_law`) the law's force, on the trajectory or on the safe
stop's ramp; otherwise force 0 with the passive controlword (the drive's enable handshake,
quick stop or disable voltage). A force other than 0 goes only to a drive whose feedback of
the cycle reported operation enabled. A law that gave no force (it failed) sends nothing: the
drive holds its last command (CST zero-order hold, supervised by the drive's watchdog).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

import can

from hil.controllers.base import Desired, Exchange, LegUnit, Measurement
from hil.node.drive import MODE_CST, all_ready
from hil.node.joint_window import DesiredRows
from hil.node.lifecycle import Phase
from hil.node.setup import NodeSetup
from hil.protocol.cia402 import CONTROLWORD, Command, State
from hil.protocol.codec import COMMAND, EXCHANGE, UNIT, Protocol

if TYPE_CHECKING:
    from hil.node.routing import LegPort
    from hil.node.supervisor import Supervisor

CycleHook = Callable[[int, int, int, float, LegUnit], None]
"""Called after each command of the control law on the trajectory: (cycle, trajectory step,
leg, force_n, unit) -- for logging only. The step is the cycle minus the activation cycle."""

Framer = Callable[..., can.Message]
CONTROLWORD_ENABLE_OPERATION = CONTROLWORD[Command.ENABLE_OPERATION]
_INACTIVE, _ACTIVE, _STOPPING = Phase.INACTIVE, Phase.ACTIVE, Phase.STOPPING
_OPERATION_ENABLED = State.OPERATION_ENABLED


def _framers(
    protocol: Protocol, fd: bool, legs: Iterable[int]
) -> tuple[dict[int, Framer], dict[int, Framer]]:
    """Typed encoders of the law's frames, one compiled call each (the same bytes as
    encode_unit_frame / encode_command / encode_exchange): per leg the command's
    (counter, force_n[, c_dq, c_dq_rate]) with mode and controlword fixed, and (classical)
    the exchange's (counter, c_dq, c_dq_rate)."""
    pattern = UNIT if fd else COMMAND
    command = {
        leg: protocol.framer(pattern, leg, mode=MODE_CST, controlword=CONTROLWORD_ENABLE_OPERATION)
        for leg in legs
    }
    exchange = {} if fd else {leg: protocol.framer(EXCHANGE, leg) for leg in legs}
    return command, exchange


class Commander:
    """Prepares, checks and sends each port's command of the cycle (``k`` passed in)."""

    def __init__(
        self,
        setup: NodeSetup,
        ports: Mapping[int, LegPort],
        supervisor: Supervisor,
        send: Callable[[can.Message, int], None],
        *,
        force_limit_n: float,
        desired_rows: DesiredRows,
        commands_seen: dict[int, set[int]],
        on_command: CycleHook | None,
    ) -> None:
        protocol = self.protocol = setup.protocol
        self.ports = ports
        self.supervisor = supervisor
        self._send = send
        self.fd = fd = setup.fd
        self.period_s = setup.period_s
        self.force_limit_n = force_limit_n
        self.desired_rows = desired_rows
        self.steps = len(desired_rows)
        self.sync_master = setup.sync_master
        self.on_command = on_command
        self._commands_seen = commands_seen
        self._leg_count = setup.leg_count
        ex_msg = protocol.message((UNIT if fd else EXCHANGE).format(leg=1))
        self._c_dq_max = float(ex_msg.signal("c_dq").maximum)
        self._c_dq_rate_max = float(ex_msg.signal("c_dq_rate").maximum)
        self._gain_every = supervisor.gain_every
        self._framers, self._exchange_framers = _framers(protocol, fd, ports)

    # --- before the law runs -------------------------------------------------------------------
    def dispatch(self, port: LegPort, m: Measurement, k: int) -> None:
        """A port's valid feedback of cycle ``k``, in any phase."""
        sup = self.supervisor
        if sup.phase is _INACTIVE:
            self.try_enable(k)
        elif sup.runs_law:
            self.prepare_and_send(port, m, k)
        else:
            self.send_passive(port, k)

    def try_enable(self, k: int) -> None:
        """INACTIVE: once every port has this cycle's feedback, either activate (every drive
        operation enabled) or send the next handshake controlword to each drive."""
        sup = self.supervisor
        ports = self.ports.values()
        if sup.finished or any(p.fed_cycle != k for p in ports):
            if sup.finished:  # after the stop: keep the drives disabled, never re-enable
                for port in ports:
                    if port.fed_cycle == k:
                        self.send_passive(port, k)
            return
        if all(p.drive.state is _OPERATION_ENABLED for p in ports):
            sup.activate(k)
            for port in ports:
                if port.prepared_cycle == k or port.measurement is None:
                    continue
                if port.desired_all is not None:
                    if len(port.observed) == self._leg_count and port.observed_cycle == k:
                        self.prepare_observed(port, k)
                    # else: the other legs' feedback is still coming; it runs then
                else:
                    self.prepare_and_send(port, port.measurement, k)
            return
        for port in ports:
            self.send_passive(port, k)

    def send_passive(self, port: LegPort, k: int) -> None:
        """Force 0 and the controlword of the phase (handshake, quick stop, disable).

        While the law drives the legs (active, or the safe stop's ramp) a port whose law gave
        no force this cycle sends nothing: its drive holds the last command (CST zero-order
        hold, supervised by the drive's watchdog) -- neither a zero force nor a disable,
        which would drop or brake a moving leg."""
        if port.done_cycle == k:
            return
        port.prepared_cycle = k
        port.done_cycle = k
        sup = self.supervisor
        if sup.runs_law:
            port.stats.cycles_held += 1
        else:
            cw = sup.passive_controlword
            if cw is None:
                ready = all_ready(p.drive for p in self.ports.values())
                cw = port.drive.handshake_controlword(ready)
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
            self._send(msg, k)
        if self.sync_master:
            self.command_seen(k, port.leg)

    def prepare_observed(self, port: LegPort, k: int) -> None:
        """Hand a ``needs_all_feedback`` unit the other legs' values, then prepare and send."""
        row = self._desired_row(k)
        if row is None:
            return
        for leg in range(1, self._leg_count + 1):
            seen = port.commands.get(leg)
            fresh = seen is not None and seen[0] == k - 1
            port.unit.observe_command(leg, seen[1] if fresh and seen is not None else None)
        for leg in range(1, self._leg_count + 1):
            if leg != port.leg:
                got = port.observed.get(leg)
                if got is None:
                    port.others_missing += 1
                port.unit.observe(leg, got, row[leg - 1])
        self.prepare_and_send(port, port.observed[port.leg], k)

    def _desired_row(self, k: int) -> tuple[Desired, ...] | None:
        sup = self.supervisor
        ramp = sup.ramp
        if sup.phase is _STOPPING and ramp is not None:
            return tuple(ramp.desired(leg, k) for leg in range(1, self._leg_count + 1))
        active = sup.active_cycle
        if active is None or not 0 <= k - active < self.steps:
            return None
        return self.desired_rows.row(k - active)

    # --- the law -------------------------------------------------------------------------------
    def _law_failed(self, port: LegPort, exc: Exception, k: int) -> None:
        """The law raised: the supervisor reacts (quick stop by default); force 0 or hold."""
        self.supervisor.law_failed(k, port.leg, exc)
        port.done_cycle = -1
        self.send_passive(port, k)

    def prepare_and_send(self, port: LegPort, measurement: Measurement, k: int) -> None:
        sup = self.supervisor
        desired: Desired | None
        if sup.phase is _STOPPING and sup.ramp is not None:
            desired = sup.ramp.desired(port.leg, k)
        else:  # the column's current block, else the next one
            active = sup.active_cycle
            if active is None:
                desired = None
            else:
                column = port.desired
                block = column.block
                i = k - active - column.start
                desired = block[i] if 0 <= i < len(block) else column.at(k - active)
        if desired is None:
            self.send_passive(port, k)
            return
        try:
            ex = port.unit.prepare(k * self.period_s, measurement, desired)
        except Exception as exc:  # the law's failure is a monitored fault, acted on
            port.prepared_cycle = k
            self._law_failed(port, exc, k)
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
            force = self._finish(port, prev, nxt, measurement, desired, k)
            if force is None:
                return
            # UNIT_<leg>, mode CST, enable operation: counter, force_n, c_dq, c_dq_rate
            self._send(self._framers[port.leg](k % 16, force, c_dq, c_dq_rate), k)
            self._command_sent(port, force, k)
        else:
            # EXCHANGE_<leg>: counter, c_dq, c_dq_rate
            self._send(self._exchange_framers[port.leg](k % 16, c_dq, c_dq_rate), k)
            port.pending_desired = desired
            self.try_finish(port, k)

    def try_finish(self, port: LegPort, k: int, *, deadline: bool = False) -> None:
        """Classical: the command once both neighbours' exchange of cycle ``k`` are in (at the
        deadline: with the values held)."""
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
        force = self._finish(port, prev, nxt, port.measurement, port.pending_desired, k)
        if force is None:
            return
        # COMMAND_<leg>, mode CST, enable operation: counter, force_n
        self._send(self._framers[port.leg](k % 16, force), k)
        self._command_sent(port, force, k)

    def _finish(
        self,
        port: LegPort,
        prev: Exchange,
        nxt: Exchange,
        measurement: Measurement,
        desired: Desired,
        k: int,
    ) -> float | None:
        """The force of eq. (18) after the checks; ``None`` if the law failed (handled)."""
        try:
            force = port.unit.update(prev, nxt)
        except Exception as exc:  # the law's failure is a monitored fault, acted on
            self._law_failed(port, exc, k)
            return None
        port.done_cycle = k
        sup = self.supervisor
        if (  # the common case costs two comparisons; the supervisor asks the monitor
            math.fabs(force) >= sup.force_limit_n
            or sup.saturated_legs
            or math.fabs(measurement.q_m - desired.q_m) > sup.tracking_limit_m
        ):
            sup.command(k, port.leg, force, measurement.q_m, desired.q_m)
        if k % self._gain_every == 0:
            sup.gains(k, port.leg, port.unit)
        limit = self.force_limit_n
        clipped = force if -limit <= force <= limit else self._clip(force, limit, port, "force")
        if port.drive.state is not _OPERATION_ENABLED:
            port.stats.force_withheld += 1
            return 0.0  # never a force to a drive that is not operation enabled
        return clipped

    def command_seen(self, cycle: int, leg: int) -> None:
        """Master: leg ``leg``'s command of ``cycle`` is out (cycle_complete() counts them)."""
        seen = self._commands_seen.get(cycle)
        if seen is None:
            seen = self._commands_seen[cycle] = set()
        seen.add(leg)

    def _command_sent(self, port: LegPort, force: float, k: int) -> None:
        if self.sync_master:  # command_seen(), inline
            seen = self._commands_seen.get(k)
            if seen is None:
                seen = self._commands_seen[k] = set()
            seen.add(port.leg)
        if self.on_command is None:
            return
        sup = self.supervisor
        active = sup.active_cycle
        if active is not None and sup.phase is _ACTIVE:
            step = k - active
            if 0 <= step < self.steps:
                self.on_command(k, step, port.leg, force, port.unit)

    @staticmethod
    def _clip(value: float, limit: float, port: LegPort, what: str) -> float:
        if math.fabs(value) <= limit:
            return value
        if what == "force":
            port.stats.force_saturated += 1
        else:
            port.stats.exchange_saturated += 1
        return math.copysign(limit, value)
