"""Faults injected into lock-step runs: each is detected within its stated time, the run ends in
its stated state, nothing raises, and the MCAP log keeps every frame up to the end.

The stated times come from the configured thresholds (README "Safety"), not from a recording:
a check over N consecutive cycles trips at the SYNC after the N-th bad cycle, i.e. at most N
cycles after the fault's first cycle; an EMCY or a statusword is seen in the cycle it is sent.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cantools
import numpy as np
import pytest

from hil.controllers.fafs import FafsUnit
from hil.logs.replay import read_log
from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
from hil.protocol.cia402 import EmcyCode, State, state_from_statusword
from hil.protocol.codec import default_dbc_path
from hil.runs.lockstep import LoopConfig, RunResult, run_lockstep
from hil.schema import validate

C = 200  # SYNC cycle at which each fault starts (trajectory step C - 3)
DURATION_S = 0.5
DEFAULTS = validate({}, MONITOR_SCHEMA)
BRAKED = {"SWITCH_ON_DISABLED", "FAULT"}


def _faults(*faults: dict[str, Any]) -> dict[str, Any]:
    return {"seed": 11, "fault": list(faults)}


def _run(tmp_path: Path, name: str, **kw: Any) -> tuple[RunResult, Path]:
    path = tmp_path / f"{name}.mcap"
    run = run_lockstep(LoopConfig(duration_s=DURATION_S, record_path=path, **kw))
    return run, path


def _first_trip(run: RunResult) -> dict[str, Any]:
    life = run.stats["lifecycle"]
    assert life[0]["to"] == "active" and life[0]["cycle"] == 3
    return life[1]


def _log_keeps_every_frame(run: RunResult, path: Path) -> None:
    """Every frame on the bus is in the log, readable to the end."""
    log = read_log(path)
    assert log.error is None
    assert run.stats["frames_recorded"] == run.stats["frames_on_bus"] == len(log.frames)
    by_id: dict[int, list[bytes]] = {}
    for _, msg in log.frames:
        by_id.setdefault(msg.arbitration_id, []).append(bytes(msg.data))
    assert by_id == run.frames


def _ended_stopped(run: RunResult, phase: str = "fault") -> None:
    assert run.stats["phase"] == phase
    assert set(run.stats["drive_states"]) <= BRAKED  # every holding brake engaged


@pytest.fixture(scope="module")
def clean() -> RunResult:
    return run_lockstep(LoopConfig(duration_s=DURATION_S))


def test_a_clean_run_enables_runs_and_stops_normally(clean: RunResult) -> None:
    life = clean.stats["lifecycle"]
    assert [(t["from"], t["to"]) for t in life] == [
        ("inactive", "active"),
        ("active", "stopping"),
        ("stopping", "inactive"),
    ]
    assert life[1]["reason"] == "end of run" and clean.stats["monitor_trips"] == []
    _ended_stopped(clean, "inactive")
    assert clean.stats["cycles"] == round(DURATION_S * 1000) + 1  # the whole trajectory


def _commands_and_states(path: Path) -> tuple[list[tuple[int, int, float, int]], dict[Any, State]]:
    """Independently of the codec: cantools decodes the log's feedback and command frames."""
    db = cantools.database.load_file(str(default_dbc_path()))
    period = 0.001
    commands: list[tuple[int, int, float, int]] = []  # (cycle, leg, force, controlword)
    states: dict[tuple[int, int], State] = {}
    for _, msg in read_log(path).frames:
        m = db.get_message_by_frame_id(msg.arbitration_id)
        cycle = round(msg.timestamp / period)
        if m.name.startswith("UNIT_") and not m.name.startswith("UNIT_HEART"):
            v = m.decode(msg.data, decode_choices=False)
            commands.append((cycle, int(m.name[-1]), float(v["force_n"]), int(v["controlword"])))
        elif m.name.startswith("FEEDBACK_FD_"):
            state = state_from_statusword(int(m.decode(msg.data, decode_choices=False)["status"]))
            assert state is not None
            states[cycle, int(m.name[-1])] = state
    return commands, states


def test_the_handshake_and_no_force_to_a_drive_not_operation_enabled(tmp_path: Path) -> None:
    run, path = _run(
        tmp_path,
        "dfault",
        faults=_faults({"kind": "drive_fault", "leg": 3, "cycle": C, "code": "over_current"}),
    )
    commands, states = _commands_and_states(path)
    first = [(cw, f) for k, leg, f, cw in commands if leg == 1][:4]
    assert first == [(0x06, 0.0), (0x07, 0.0), (0x0F, 0.0), (0x0F, first[3][1])]
    assert [states[k, 1] for k in range(4)] == [
        State.SWITCH_ON_DISABLED,
        State.READY_TO_SWITCH_ON,
        State.SWITCHED_ON,
        State.OPERATION_ENABLED,
    ]
    forces = [(k, leg) for k, leg, f, _ in commands if f != 0.0]
    assert len(forces) > 6 * (C - 3)
    for k, leg in forces:  # a force only to a drive that reported operation enabled
        assert states[k, leg] is State.OPERATION_ENABLED, (k, leg)
    assert any(states[k, 3] is State.FAULT_REACTION_ACTIVE for k in range(C, C + 5))
    _log_keeps_every_frame(run, path)


SCENARIOS: dict[str, tuple[dict[str, Any], str, int | None, int]] = {
    # name: (LoopConfig extras, first check tripped, leg, stated detection (cycles after C))
    "feedback dropped": (
        {
            "faults": _faults(
                {
                    "kind": "drop",
                    "messages": ["FEEDBACK_FD_2"],
                    "direction": "tx",
                    "from_cycle": C,
                    "to_cycle": C + 9,
                }
            )
        },
        "feedback_timeout",
        2,
        DEFAULTS["feedback_timeout"]["cycles"],
    ),
    "feedback delayed one period": (
        {
            "faults": _faults(
                {
                    "kind": "delay",
                    "messages": ["FEEDBACK_FD_3"],
                    "direction": "tx",
                    "from_cycle": C,
                    "delay_periods": 1,
                }
            )
        },
        "feedback_timeout",
        3,
        DEFAULTS["feedback_timeout"]["cycles"],
    ),
    "feedback corrupted": (
        {
            "faults": _faults(
                {
                    "kind": "corrupt",
                    "messages": ["FEEDBACK_FD_5"],
                    "direction": "tx",
                    "from_cycle": C,
                    "to_cycle": C + 2,
                }
            )
        },
        "feedback_timeout",
        5,
        DEFAULTS["feedback_timeout"]["cycles"],
    ),
    "command corrupted on the way to the drive": (  # the drive's watchdog, then its EMCY
        {
            "faults": _faults(
                {
                    "kind": "corrupt",
                    "messages": ["UNIT_4"],
                    "direction": "rx",
                    "from_cycle": C,
                    "to_cycle": C + 4,
                }
            )
        },
        "drive",
        4,
        3 + 1,  # drive.command_timeout_periods = 3, EMCY seen in the next cycle
    ),
    "sensor stuck": (
        {"faults": _faults({"kind": "sensor_stuck", "leg": 2, "from_cycle": C})},
        "sensor",
        2,
        DEFAULTS["sensor"]["cycles"],
    ),
    "sensor noisy (1 mm)": (
        {
            "faults": _faults(
                {
                    "kind": "sensor_noise",
                    "leg": 5,
                    "from_cycle": C,
                    "sigma_m": 1e-3,
                    "sigma_m_s": 0.0,
                }
            )
        },
        "sensor",
        5,
        DEFAULTS["sensor"]["cycles"] + 2,
    ),
    "drive fault": (
        {
            "faults": _faults(
                {"kind": "drive_fault", "leg": 3, "cycle": C, "code": "over_temperature"}
            )
        },
        "drive",
        3,
        0,
    ),
    "emulator killed": (
        {"faults": _faults({"kind": "kill", "cycle": C})},
        "feedback_timeout",
        1,
        DEFAULTS["feedback_timeout"]["cycles"],
    ),
    "payload x15 (beyond the drives)": (
        {"faults": _faults({"kind": "payload", "cycle": C, "mass_factor": 15.0})},
        # the adaptive law needs time to push to the limit (measured: 0.14 s), then
        # force.cycles = 20 at the limit; stated: within 0.2 s
        "force",
        None,
        200,
    ),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_fault_is_detected_in_time_and_ends_stopped(tmp_path: Path, name: str) -> None:
    extras, check, leg, within = SCENARIOS[name]
    run, path = _run(tmp_path, "scenario", **extras)
    trip = _first_trip(run)
    assert trip["to"] == "stopping" and trip["reason"].startswith(check), trip
    if leg is not None:
        assert f"leg {leg}:" in trip["reason"]
    assert C <= trip["cycle"] <= C + within, trip
    assert run.stats["lifecycle"][-1]["to"] == "fault"
    if name == "emulator killed":  # nobody answers: the drives' state is unknown
        assert run.stats["phase"] == "fault"
        assert "did not all report braked" in run.stats["lifecycle"][-1]["reason"]
    else:
        _ended_stopped(run)
    _log_keeps_every_frame(run, path)


def test_duplicated_frames_are_rejected_and_change_nothing(
    tmp_path: Path, clean: RunResult
) -> None:
    run, path = _run(
        tmp_path,
        "dup",
        faults=_faults(
            {
                "kind": "duplicate",
                "messages": ["FEEDBACK_FD_1"],
                "direction": "tx",
                "from_cycle": C,
                "to_cycle": C + 99,
            }
        ),
    )
    assert run.stats["controller_rejections"].get("stale") == 100
    assert run.stats["monitor_counts"] == {"stale": 2}  # warnings: 50 per 1000-cycle window
    _ended_stopped(run, "inactive")
    assert np.array_equal(run.log.force, clean.log.force)
    _log_keeps_every_frame(run, path)


def test_a_payload_change_within_the_drives_is_absorbed(tmp_path: Path, clean: RunResult) -> None:
    run, path = _run(
        tmp_path, "payload", faults=_faults({"kind": "payload", "cycle": C, "mass_factor": 1.3})
    )
    assert run.stats["monitor_trips"] == []
    _ended_stopped(run, "inactive")
    after = slice(C - 3 + 50, None)
    assert not np.array_equal(run.log.force[after], clean.log.force[after])
    assert np.mean(run.log.force[after]) > 1.1 * np.mean(clean.log.force[after])  # holds it
    err = np.abs(run.log.q - run.log.q_desired).max()
    assert err < DEFAULTS["tracking"]["limit_m"]
    _log_keeps_every_frame(run, path)


def test_a_killed_controller_faults_every_drive_on_sync_timeout(tmp_path: Path) -> None:
    run, path = _run(tmp_path, "kill", kill_controller_at_cycle=C)
    emcy = run.stats["emcy_sent"]
    assert sorted(leg for _, leg, _ in emcy) == [1, 2, 3, 4, 5, 6]
    assert {code for _, _, code in emcy} == {EmcyCode.COMMUNICATION}
    # drive.sync_timeout_periods = 2: the second period without SYNC
    assert all(C <= cycle <= C + 2 for cycle, _, _ in emcy)
    assert run.stats["drive_states"] == ["FAULT"] * 6
    _log_keeps_every_frame(run, path)


def test_nan_in_the_control_law_quick_stops(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = FafsUnit._update
    step = C - 3

    def poisoned(self: FafsUnit, *args: float) -> float:
        force = original(self, *args)
        return math.nan if self._leg_index == 1 and self._t_pending_s >= C * 0.001 else force

    monkeypatch.setattr(FafsUnit, "_update", poisoned)
    run, path = _run(tmp_path, "nan")
    trip = _first_trip(run)
    assert trip["cycle"] == C and trip["reason"].startswith("non_finite: leg 2:"), trip
    assert "non-finite force" in trip["reason"] and step > 0
    assert run.stats["stop_phases"][0] == (C, "quick_stop")  # no ramp with an untrusted law
    _ended_stopped(run)
    _log_keeps_every_frame(run, path)


@pytest.mark.parametrize(
    ("monitor", "check"),
    [
        ({"gains": {"K_r_hat_max": 50_001.0}}, "gains"),
        ({"velocity": {"limit_m_s": 0.2}}, "velocity"),
        ({"tracking": {"limit_m": 0.001}}, "tracking"),
        ({"stroke": {"margin_m": 0.6}}, "stroke"),
    ],
)
def test_configured_limits_trip_with_a_safe_stop(
    tmp_path: Path, monitor: dict[str, Any], check: str
) -> None:
    run, path = _run(tmp_path, check, monitor=monitor)
    trip = _first_trip(run)
    assert trip["reason"].startswith(check), trip
    assert run.stats["stop_phases"][0][1] == "ramp"  # the default reaction: controlled stop
    _ended_stopped(run)
    _log_keeps_every_frame(run, path)


def test_a_drive_fault_during_the_handshake_ends_in_fault_without_motion(tmp_path: Path) -> None:
    run, path = _run(
        tmp_path,
        "enable",
        faults=_faults({"kind": "drive_fault", "leg": 6, "cycle": 1, "code": "over_current"}),
    )
    life = run.stats["lifecycle"]
    assert [t["to"] for t in life] == ["stopping", "fault"] and "leg 6" in life[0]["reason"]
    assert run.stats["active_cycle"] is None and run.stats["cycles"] == 0
    commands, _ = _commands_and_states(path)
    assert all(f == 0.0 for _, _, f, _ in commands)
    _ended_stopped(run)
