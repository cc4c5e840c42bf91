"""The controller node's supervisor (hil.node.supervisor): the only part that asks the monitor,
once per cycle for the cycle's observations and in the frame only for the reactions that
must come before a command; and what the command path reads of its decisions."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from hil.controllers.base import Desired, Measurement, make_leg_units
from hil.node.drive import Drive
from hil.node.joint_window import TabledRows
from hil.node.lifecycle import Phase
from hil.node.monitor import Monitor
from hil.node.routing import LegPort, neighbours
from hil.node.safe_stop import load_config
from hil.node.setup import NodeSetup
from hil.node.supervisor import Supervisor
from hil.protocol.cia402 import CONTROLWORD, Command, State
from hil.protocol.codec import Protocol
from hil.runs.lockstep import LoopConfig, run_lockstep

PERIOD_S = 0.001
LEGS = tuple(range(1, 7))
STEPS = 20
DISABLE = CONTROLWORD[Command.DISABLE_VOLTAGE]
QUICK_STOP = CONTROLWORD[Command.QUICK_STOP]


def _supervisor(
    monitor: dict[str, Any] | None = None, safe_stop: dict[str, Any] | None = None
) -> Supervisor:
    proto = Protocol.load()
    setup = NodeSetup(proto, proto.decoder(), True, PERIOD_S, True)
    rows = TabledRows([tuple(Desired(3.5, 0.0, 0.0) for _ in LEGS) for _ in range(STEPS)])
    drives = {leg: Drive(leg) for leg in LEGS}
    units = make_leg_units("fafs", period_s=PERIOD_S)
    ports = {
        leg: LegPort(leg, units[leg - 1], rows.column(leg), *neighbours(leg), drives[leg])
        for leg in LEGS
    }
    checks = Monitor(monitor, legs=LEGS, period_s=PERIOD_S, stroke_m=(2.9, 4.4), force_limit_n=5e4)
    return Supervisor(
        "test",
        setup,
        checks,
        load_config(safe_stop),
        ports=ports,
        drives=drives,
        desired_rows=rows,
        stop_at_end=True,
    )


def _cycle(sup: Supervisor, k: int, state: State, fed: tuple[int, ...] = LEGS) -> None:
    """SYNC k, then every leg in ``fed`` reports ``state`` and a measurement at rest."""
    sup.on_sync(k - 1, k)
    for leg in fed:
        port = sup._ports[leg]
        port.drive.state = state
        port.fed_cycle = k
        m = port.measurement = Measurement(3.5, 0.0)
        sup.feedback(k, port, m, state)


def _active(sup: Supervisor, at: int = 3) -> None:
    for k in range(at):
        _cycle(sup, k, State.SWITCHED_ON)
    _cycle(sup, at, State.OPERATION_ENABLED)
    sup.activate(at)
    assert sup.phase is Phase.ACTIVE and sup.runs_law and sup.active_cycle == at


def test_before_activation_the_passive_controlword_is_the_handshake() -> None:
    sup = _supervisor()
    assert sup.phase is Phase.INACTIVE and not sup.runs_law
    assert sup.passive_controlword is None  # None: each drive's handshake step


def test_a_feedback_trip_starts_the_stop_in_its_own_frame() -> None:
    """A leg beyond its stroke: the ramp begins in that cycle, before the leg's command (the
    command path then takes its desired values from the ramp)."""
    sup = _supervisor()
    _active(sup)
    port = sup._ports[2]
    port.fed_cycle = 5
    sup.feedback(5, port, Measurement(4.5, 0.0), State.OPERATION_ENABLED)
    assert sup.phase is Phase.STOPPING and sup.stop_phase == "ramp"
    assert sup.runs_law  # the law keeps driving the legs, on the ramp
    assert sup.ramp is not None and sup.ramp.start_cycle == 5
    assert sup.stop_log == [(5, "ramp")]
    assert [t.check for t in sup.monitor.trips] == ["stroke"]
    # a trip with reaction quick stop during the ramp: the controlled stop is not trusted
    sup.law_failed(5, 3, FloatingPointError("nan"))
    assert sup.stop_phase == "quick_stop" and not sup.runs_law
    assert sup.passive_controlword == QUICK_STOP
    # the drives brake: the stop completes at the next SYNC, in FAULT
    for d in sup._drives.values():
        d.state = State.SWITCH_ON_DISABLED
    sup.on_sync(5, 6)
    assert sup.phase is Phase.FAULT and sup.finished
    assert sup.passive_controlword == QUICK_STOP  # the controlword that ended the stop


def test_a_drive_that_leaves_operation_enabled_trips_with_its_emcy() -> None:
    sup = _supervisor()
    _active(sup)
    port = sup._ports[4]
    port.drive.on_emcy({"error_code": 0x2310, "error_register": 3, "reason": 3})
    sup.feedback(6, port, Measurement(3.5, 0.0), State.FAULT_REACTION_ACTIVE)
    trip = sup.monitor.trips[-1]
    assert (trip.check, trip.leg, trip.cycle) == ("drive", 4, 6)
    assert "now fault reaction active (EMCY 0x2310 (over current)" in trip.message
    assert sup.phase is Phase.STOPPING


def test_the_per_cycle_evaluation_asks_the_monitor_once_with_the_cycles_observations() -> None:
    sup = _supervisor(monitor={"feedback_timeout": {"cycles": 2}})
    _active(sup)
    calls: list[tuple[int, set[int], set[int]]] = []
    evaluate = sup.monitor.end_of_cycle

    def spy(cycle: int, fed: Any, late: Any, events: Any) -> Any:
        calls.append((cycle, set(fed), set(late)))
        return evaluate(cycle, fed, late, events)

    sup.monitor.end_of_cycle = spy  # type: ignore[method-assign]
    _cycle(sup, 4, State.OPERATION_ENABLED)
    _cycle(sup, 5, State.OPERATION_ENABLED, fed=(1, 2, 3, 4, 6))  # leg 5 silent
    sup._ports[5].late_cycle = 5  # ... but its feedback of an older cycle came
    _cycle(sup, 6, State.OPERATION_ENABLED, fed=(1, 2, 3, 4, 6))
    assert sup.phase is Phase.ACTIVE
    sup.on_sync(6, 7)  # the second cycle without leg 5's feedback closes: the trip
    assert [c[0] for c in calls] == [3, 4, 5, 6]  # one evaluation per cycle, in order
    assert calls[2] == (5, {1, 2, 3, 4, 6}, {5})
    trip = sup.monitor.trips[-1]
    assert (trip.check, trip.leg, trip.cycle) == ("feedback_timeout", 5, 6)
    assert sup.phase is Phase.STOPPING and sup.ramp is not None and sup.ramp.start_cycle == 6


def test_the_enable_timeout_disables_and_ends_in_fault() -> None:
    sup = _supervisor(monitor={"enable": {"timeout_cycles": 4}})
    for k in range(4):
        _cycle(sup, k, State.SWITCHED_ON)
        assert sup.phase is Phase.INACTIVE
    sup.on_sync(3, 4)
    assert sup.phase is Phase.STOPPING and sup.stop_phase == "disable"
    assert sup.passive_controlword == DISABLE
    assert "not operation enabled after 4 cycles: leg 1 switched on" in sup.stop_reason
    for d in sup._drives.values():
        d.state = State.SWITCH_ON_DISABLED
    sup.on_sync(4, 5)
    assert sup.phase is Phase.FAULT and sup.finished and sup.passive_controlword == DISABLE


def test_the_end_of_the_trajectory_runs_the_safe_stop_to_inactive() -> None:
    sup = _supervisor(safe_stop={"hold_cycles": 2})
    _active(sup, at=3)
    k = 3
    while not sup.finished and k < 200:
        k += 1
        braked = sup.stop_phase == "quick_stop"
        _cycle(sup, k, State.SWITCH_ON_DISABLED if braked else State.OPERATION_ENABLED)
        if k == 3 + STEPS - 1:
            assert sup.phase is Phase.ACTIVE  # the last step of the trajectory
    assert sup.lifecycle.history[1].cycle == 3 + STEPS  # the first cycle past its end
    assert [p for _, p in sup.stop_log] == ["ramp", "quick_stop"]
    ramp = sup.ramp
    assert ramp is not None and sup.stop_log[1][0] == ramp.end_cycle + 2 + 1
    assert sup.phase is Phase.INACTIVE and sup.finished and sup.monitor.trips[:] == []
    assert sup.passive_controlword == QUICK_STOP


def test_a_warning_changes_nothing() -> None:
    sup = _supervisor(monitor={"velocity": {"limit_m_s": 0.5, "reaction": "warn"}})
    _active(sup)
    sup.feedback(4, sup._ports[1], Measurement(3.5, 0.9), State.OPERATION_ENABLED)
    assert sup.monitor.counts == Counter({"velocity": 1})
    assert sup.phase is Phase.ACTIVE and sup.runs_law


SUPERVISOR = str(Path("hil/node/supervisor.py"))
MONITOR = str(Path("hil/node/monitor.py"))
MONITOR_CALLS = ("feedback", "command", "gains", "non_finite", "drive", "enable_timeout")


@pytest.mark.parametrize(
    "faults",
    [
        None,
        {"seed": 1, "fault": [{"kind": "sensor_stuck", "leg": 2, "from_cycle": 120}]},
        {"seed": 1, "fault": [{"kind": "drive_fault", "leg": 4, "cycle": 120, "code": "sensor"}]},
    ],
    ids=["clean", "sensor stuck", "drive fault"],
)
def test_in_a_run_only_the_supervisor_asks_the_monitor_and_once_per_cycle(
    monkeypatch: pytest.MonkeyPatch, faults: dict[str, Any] | None
) -> None:
    callers: Counter[str] = Counter()
    evaluated: list[int] = []

    def spy(name: str) -> Any:
        original = getattr(Monitor, name)

        def call(self: Monitor, *args: Any, **kw: Any) -> Any:
            caller = sys._getframe(1).f_code.co_filename
            callers[caller] += 1
            if name == "end_of_cycle":
                evaluated.append(args[0])
            return original(self, *args, **kw)

        return call

    for name in (*MONITOR_CALLS, "end_of_cycle"):
        monkeypatch.setattr(Monitor, name, spy(name))
    run = run_lockstep(LoopConfig(duration_s=0.2, faults=faults))
    # (the monitor's own calls: gains() reports a NaN gain through non_finite())
    assert callers and all(c.endswith((SUPERVISOR, MONITOR)) for c in callers), callers
    assert evaluated == list(range(len(evaluated)))  # each cycle once, none skipped
    # every cycle up to the end of the run (or the fault: the monitor is done then)
    last = run.stats["lifecycle"][-1]["cycle"]
    assert len(evaluated) >= last
