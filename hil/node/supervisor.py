"""The supervisor of a controller node: it takes the cycle's observations, asks the monitor
(:mod:`hil.node.monitor`) and decides the lifecycle (:mod:`hil.node.lifecycle`) and the safe
stop (:mod:`hil.node.safe_stop`). Nothing else in the node asks the monitor or changes the
phase.

**Once per cycle** (:meth:`Supervisor.on_sync`, at the next SYNC): what the cycle's traffic
left -- the legs whose feedback came (or came late, of an older cycle), the decoder's new
events (alive-counter jumps, stale frames, CRC failures) and the SYNC overruns -- goes to the
monitor in one evaluation (``feedback_timeout`` and the windowed checks); then the enable
timeout, the end of the trajectory and the progress of a stop.

**In the frame** (the reaction must come before the leg's own command of this cycle, and
before the next legs' commands: a stop that begins mid-cycle gives every later command of the
cycle the ramp): a leg's feedback (stroke, velocity, sensor consistency, the drive's state),
the law's command when it is at a limit (force, tracking; the common case costs two
comparisons here, not a call), the adaptive gains every ``gains.every_cycles`` cycles and a
law that raised. Each goes through one method here, which asks the monitor and applies the
trip.

What the command path reads every frame is kept as plain attributes, refreshed on every
change of phase or stop phase: :attr:`phase`, :attr:`runs_law` (the law drives the legs:
active, or the safe stop's ramp and hold), :attr:`passive_controlword` (``None``: the enable
handshake), :attr:`active_cycle` and :attr:`ramp`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Set
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from hil.controllers.base import LegUnit, Measurement
from hil.node.drive import FAULTED, Drive, all_braked
from hil.node.joint_window import DesiredRows
from hil.node.lifecycle import Lifecycle, Phase
from hil.node.monitor import Monitor, Trip
from hil.node.safe_stop import Ramp
from hil.node.setup import NodeSetup
from hil.protocol.cia402 import CONTROLWORD, Command, State
from hil.protocol.codec import Reason

if TYPE_CHECKING:
    from hil.node.routing import LegPort

# Enum members as module constants for the hot path (a class attribute through EnumType costs
# about ten times a module constant on CPython 3.11)
_INACTIVE, _ACTIVE, _STOPPING, _FAULT = Phase.INACTIVE, Phase.ACTIVE, Phase.STOPPING, Phase.FAULT
_OPERATION_ENABLED = State.OPERATION_ENABLED
_QUICK_STOP = CONTROLWORD[Command.QUICK_STOP]
_DISABLE = CONTROLWORD[Command.DISABLE_VOLTAGE]
_NO_LEGS: frozenset[int] = frozenset()
_NO_EVENTS: Mapping[str, int] = MappingProxyType(
    dict.fromkeys(("counter_jump", "stale", "crc_failure", "sync_overrun"), 0)
)


class Supervisor:
    """Lifecycle, monitor and safe stop of one controller node."""

    def __init__(
        self,
        name: str,
        setup: NodeSetup,
        monitor: Monitor,
        stop_config: Mapping[str, Any],
        *,
        ports: Mapping[int, LegPort],
        drives: Mapping[int, Drive],
        desired_rows: DesiredRows,
        stop_at_end: bool,
    ) -> None:
        self.lifecycle = Lifecycle(name)
        self.monitor = monitor
        self.stop_config = stop_config
        self.stop_at_end = stop_at_end
        self.period_s = setup.period_s
        self._ports = ports
        self._drives = drives  # every leg's: the master ends the run when all are braked
        self._rows = desired_rows
        self._steps = len(desired_rows)
        self._decoder = setup.decoder
        self.ramp: Ramp | None = None
        self.stop_phase: str | None = None  # "ramp", "hold", "quick_stop", "disable"
        self.stop_reason = ""
        self.stop_log: list[tuple[int, str]] = []  # (cycle, stop phase entered)
        self.finished = False
        self._stop_target = Phase.FAULT
        self._stop_phase_cycle = -1
        self._final_controlword = _DISABLE
        self.overruns = 0
        self._events_seen: dict[str, int] = {}
        self._events_marker = (0, 0, 0)  # decoder events + overruns at the last cycle's end
        self._read_thresholds(monitor)
        self._refresh()

    def _read_thresholds(self, monitor: Monitor) -> None:
        """What the command path compares every frame, read once (``saturated_legs``: the
        monitor's own set, which it updates in place)."""
        self.force_limit_n = monitor.force_limit_n
        self.tracking_limit_m = monitor.tracking_limit_m
        self.saturated_legs = monitor.saturated_legs
        self.gain_every = int(monitor.config["gains"]["every_cycles"])
        self._check_feedback = monitor.feedback

    def _refresh(self) -> None:
        """The attributes the command path reads every frame, after a change."""
        lifecycle = self.lifecycle
        phase = self.phase = lifecycle.phase
        self.active_cycle = lifecycle.active_cycle
        stop_phase = self.stop_phase
        self.runs_law = phase is _ACTIVE or (phase is _STOPPING and stop_phase in ("ramp", "hold"))
        if phase is _INACTIVE and not self.finished and stop_phase is None:
            self.passive_controlword: int | None = None  # the enable handshake
        elif stop_phase == "quick_stop":
            self.passive_controlword = _QUICK_STOP
        elif self.finished:
            # after the stop: the controlword that ended it (a node hosting some legs may be
            # done before the master ends the run; the drives stay disabled either way)
            self.passive_controlword = self._final_controlword
        else:
            self.passive_controlword = _DISABLE

    def _go(self, target: Phase, cycle: int, reason: str) -> None:
        self.lifecycle.go(target, cycle, reason)
        self._refresh()

    def _enter(self, stop_phase: str, cycle: int) -> None:
        self.stop_phase = stop_phase
        self._stop_phase_cycle = cycle
        self.stop_log.append((cycle, stop_phase))
        self._refresh()

    # --- once per cycle ------------------------------------------------------------------------
    def on_sync(self, previous: int, cycle: int) -> None:
        """SYNC ``cycle``: cycle ``previous``'s observations to the monitor (``previous`` < 0:
        none yet), then what the new cycle begins with."""
        if previous >= 0:
            self._end_of_cycle(previous)
        phase = self.phase
        if phase is _INACTIVE and not self.finished:
            waiting = ", ".join(
                f"leg {leg} {p.drive.label}"
                for leg, p in self._ports.items()
                if p.drive.state is not _OPERATION_ENABLED
            )
            self.apply(self.monitor.enable_timeout(cycle, waiting), cycle)
        elif phase is _ACTIVE:
            active = self.active_cycle
            if active is not None and cycle - active >= self._steps:
                if self.stop_at_end:
                    self._begin_stop("end of run", Phase.INACTIVE, cycle, ramp=True)
                else:
                    self._go(Phase.STOPPING, cycle, "end of run (no stop)")
                    self.finished = True
                    self._go(Phase.INACTIVE, cycle, "end of run")
        elif phase is _STOPPING:
            self._progress_stop(cycle)

    def _events(self) -> Mapping[str, int]:
        """The decoder's events and the overruns since the last cycle, per check name."""
        d = self._decoder
        marker = (d.jumps_accepted, d.rejected, self.overruns)
        if marker == self._events_marker:
            return _NO_EVENTS  # no rejection, accepted jump or overrun since the last cycle
        self._events_marker = marker
        rejections = d.rejections
        counts = {
            "counter_jump": d.jumps_accepted + rejections[Reason.COUNTER_JUMP],
            "stale": rejections[Reason.STALE],
            "crc_failure": rejections[Reason.BAD_CRC],
            "sync_overrun": self.overruns,
        }
        events = {k: v - self._events_seen.get(k, 0) for k, v in counts.items()}
        self._events_seen = counts
        return events

    def _end_of_cycle(self, cycle: int) -> None:
        events = self._events()
        phase = self.phase
        if phase is _FAULT or self.finished:
            return
        ports = self._ports
        all_fed, any_late = True, False  # the common case: no set built
        for p in ports.values():
            if p.fed_cycle != cycle:
                all_fed = False
            if p.late_cycle == cycle:
                any_late = True
        fed: Set[int] = ports.keys()
        if not all_fed and phase is not _INACTIVE:
            # (before activation the enable timeout supervises feedback: every leg is fed)
            fed = {leg for leg, p in ports.items() if p.fed_cycle == cycle}
        late: Set[int] = _NO_LEGS
        if any_late:
            late = {leg for leg, p in ports.items() if p.late_cycle == cycle}
        for trip in self.monitor.end_of_cycle(cycle, fed, late, events):
            self.apply(trip, cycle)

    def note_overrun(self, missed: int) -> None:
        """Realtime master: a SYNC came ``missed`` periods late (counted by the monitor)."""
        self.overruns += max(missed, 1)

    # --- in the frame --------------------------------------------------------------------------
    def feedback(self, cycle: int, port: LegPort, m: Measurement, state: State | None) -> None:
        """A leg's valid feedback of this cycle: the monitor's feedback checks and the drive's
        state (left operation enabled while active; a fault during the enable)."""
        phase = self.phase
        if phase is _ACTIVE or phase is _STOPPING:
            trip = self._check_feedback(cycle, port.leg, m.q_m, m.q_dot_m_s)
            if trip is not None:
                self.apply(trip, cycle)
            if self.phase is _ACTIVE and state is not _OPERATION_ENABLED:
                label = state.label if state else "undefined"
                self.drive_fault(cycle, port.drive, f"drive left operation enabled: now {label}")
        elif phase is _INACTIVE and state is not None and state in FAULTED:
            self.drive_fault(cycle, port.drive, f"drive in {state.label} during the enable")

    def watched(self, cycle: int, drive: Drive, previous: State | None) -> None:
        """A drive another node commands reported its state: while active, one that leaves
        operation enabled stops this node too."""
        state = drive.state
        if (
            self.phase is _ACTIVE
            and previous is _OPERATION_ENABLED
            and state is not _OPERATION_ENABLED
        ):
            label = state.label if state else "undefined"
            what = f"drive (of another node) left operation enabled: now {label}"
            self.apply(self.monitor.drive(cycle, drive.leg, what), cycle)

    def drive_fault(self, cycle: int, drive: Drive, what: str) -> None:
        self.apply(self.monitor.drive(cycle, drive.leg, drive.explain(what)), cycle)

    def command(self, cycle: int, leg: int, force_n: float, q_m: float, qd_m: float) -> None:
        """The law's (unclipped) force at a limit, or a tracking error beyond its limit."""
        self.apply(self.monitor.command(cycle, leg, force_n, q_m, qd_m), cycle)

    def gains(self, cycle: int, leg: int, unit: LegUnit) -> None:
        self.apply(self.monitor.gains(cycle, leg, unit.adaptive_gains()), cycle)

    def law_failed(self, cycle: int, leg: int, exc: Exception) -> None:
        """The control law raised (non-finite input/output, a state error): not swallowed --
        recorded with its message and acted on (quick stop by default)."""
        self.apply(self.monitor.non_finite(cycle, leg, f"{type(exc).__name__}: {exc}"), cycle)

    # --- lifecycle and the safe stop -----------------------------------------------------------
    def activate(self, cycle: int) -> None:
        self._go(Phase.ACTIVE, cycle, "every drive operation enabled")

    def apply(self, trip: Trip | None, cycle: int) -> None:
        """Apply a monitor trip's reaction (warnings are only recorded)."""
        if trip is None or trip.reaction == "warn" or self.finished:
            return
        phase = self.phase
        k = max(cycle, 0)
        if phase is _INACTIVE:
            # nothing moves yet (every drive braked or just enabled with force 0): disable
            self.stop_reason = str(trip)
            self._stop_target = Phase.FAULT
            self._go(Phase.STOPPING, k, str(trip))
            self._enter("disable", k)
        elif phase is _ACTIVE:
            self._begin_stop(str(trip), Phase.FAULT, k, ramp=trip.reaction == "safe_stop")
        elif phase is _STOPPING:
            # a trip during the ramp means the controlled stop is not working: quick stop
            self._stop_target = Phase.FAULT
            if self.stop_phase in ("ramp", "hold"):
                self.stop_reason += f"; then {trip}"
                self._enter("quick_stop", k)

    def _progress_stop(self, cycle: int) -> None:
        cfg = self.stop_config
        since_s = (cycle - self._stop_phase_cycle) * self.period_s
        if self.stop_phase in ("ramp", "hold"):
            ramp = self.ramp
            if ramp is not None and cycle > ramp.end_cycle:
                self.stop_phase = "hold"  # the law still drives the legs: nothing to refresh
                if cycle > ramp.end_cycle + cfg["hold_cycles"]:
                    self._enter("quick_stop", cycle)
        elif self.stop_phase == "quick_stop":
            if all_braked(self._drives.values()):
                self._complete_stop(cycle)
            elif since_s > cfg["quick_stop_timeout_s"]:
                self._enter("disable", cycle)
        elif self.stop_phase == "disable" and (
            all_braked(self._drives.values()) or since_s > cfg["quick_stop_timeout_s"]
        ):
            self._complete_stop(cycle)

    def _complete_stop(self, cycle: int) -> None:
        if self.stop_phase == "quick_stop":
            self._final_controlword = _QUICK_STOP
        braked = all_braked(self._drives.values())
        how = "drives braked" if braked else "drives did not all report braked"
        self.stop_phase = None
        self.finished = True
        self._go(self._stop_target, cycle, f"stop complete ({how}) after: {self.stop_reason}")

    def _begin_stop(self, reason: str, target: Phase, cycle: int, *, ramp: bool) -> None:
        self.stop_reason = reason
        self._stop_target = target
        self._go(Phase.STOPPING, cycle, reason)
        if not ramp:
            self._enter("quick_stop", cycle)
            return
        # Every leg gets a ramp (a unit with needs_all_feedback uses all six). Start: the leg's
        # last measurement (own legs; other legs as a needs_all_feedback unit observed them),
        # else its desired values. Duration: from every leg's desired speed, so that nodes
        # hosting different legs stop together; after a trip also from the measured speeds.
        rows, steps = self._rows, self._steps
        active = self.active_cycle
        step = (cycle - active if active is not None else None) or 0
        row = rows.row(min(max(step, 0), steps - 1)) if steps else ()
        fastest = max((abs(d.q_dot_m_s) for d in row), default=0.0)
        observed: dict[int, Measurement] = {}
        for port in self._ports.values():
            if port.desired_all is not None:
                observed.update(port.observed)
        state: dict[int, tuple[float, float]] = {}
        for leg in self._drives:
            own = self._ports.get(leg)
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

    def max_cycles(self, steps: int) -> int:
        """Upper bound of the SYNC cycles of a run: enable handshake, trajectory, stop."""
        c, stop = self.monitor.config, self.stop_config
        stop_s = (
            c["velocity"]["limit_m_s"] / stop["decel_m_s2"]
            + stop["hold_cycles"] * self.period_s
            + 2 * stop["quick_stop_timeout_s"]
        )
        return c["enable"]["timeout_cycles"] + steps + math.ceil(stop_s / self.period_s) + 20
