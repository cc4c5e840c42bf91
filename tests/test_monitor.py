"""The per-cycle checks, the safe-stop ramp, the lifecycle table and the config schema."""

from __future__ import annotations

import itertools
import math

import pytest

from hil.errors import ConfigError
from hil.node.lifecycle import Lifecycle, Phase
from hil.node.monitor import Monitor
from hil.node.safe_stop import Ramp, load_config
from hil.protocol.cia402 import (
    CONTROLWORD,
    TRANSITIONS,
    Command,
    State,
    command_from_controlword,
    next_state,
    state_from_statusword,
    statusword,
)
from hil.schema import Field, validate

PERIOD_S = 0.001


def _monitor(**config: object) -> Monitor:
    return Monitor(
        config, legs=(1, 2), period_s=PERIOD_S, stroke_m=(2.9, 4.4), force_limit_n=50000.0
    )


# --- CiA 402 facts against the reference table (shared/reference/can-conventions.md) --------
@pytest.mark.parametrize(
    ("sw", "state"),
    [
        (0x00, State.NOT_READY_TO_SWITCH_ON),
        (0x40, State.SWITCH_ON_DISABLED),
        (0x21, State.READY_TO_SWITCH_ON),
        (0x23, State.SWITCHED_ON),
        (0x27, State.OPERATION_ENABLED),
        (0x07, State.QUICK_STOP_ACTIVE),
        (0x0F, State.FAULT_REACTION_ACTIVE),
        (0x08, State.FAULT),
        (0x37, State.OPERATION_ENABLED),  # voltage enabled bit set
        (0xB7, State.OPERATION_ENABLED),  # and warning
        (0x18, State.FAULT),
    ],
)
def test_statusword_decodes_with_the_cia402_masks(sw: int, state: State) -> None:
    assert state_from_statusword(sw) is state


def test_every_state_round_trips_through_its_statusword() -> None:
    for state in State:
        assert state_from_statusword(statusword(state)) is state
        assert state_from_statusword(statusword(state, warning=True)) is state


@pytest.mark.parametrize(
    ("cw", "command"),
    [
        (0x06, Command.SHUTDOWN),
        (0x07, Command.SWITCH_ON),
        (0x0F, Command.ENABLE_OPERATION),
        (0x00, Command.DISABLE_VOLTAGE),
        (0x02, Command.QUICK_STOP),
        (0x0E, Command.SHUTDOWN),  # bit 3 does not matter for shutdown
        (0x0B, Command.QUICK_STOP),
    ],
)
def test_controlword_commands(cw: int, command: Command) -> None:
    assert command_from_controlword(cw) is command


def test_fault_reset_is_the_rising_edge_of_bit_7() -> None:
    assert command_from_controlword(0x80, previous=0x00) is Command.FAULT_RESET
    assert command_from_controlword(0x80, previous=0x80) is None
    assert next_state(State.FAULT, command_from_controlword(0x80, 0x00)) is State.SWITCH_ON_DISABLED


def test_enable_path_and_every_listed_transition() -> None:
    s = State.SWITCH_ON_DISABLED
    for cw, expected in (
        (0x06, State.READY_TO_SWITCH_ON),
        (0x07, State.SWITCHED_ON),
        (0x0F, State.OPERATION_ENABLED),
    ):
        s = next_state(s, command_from_controlword(cw))
        assert s is expected
    assert next_state(s, Command.QUICK_STOP) is State.QUICK_STOP_ACTIVE
    assert next_state(State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION) is State.QUICK_STOP_ACTIVE
    # no controlword leaves fault except the reset; none enters operation enabled but from
    # switched on
    for (source, command), target in TRANSITIONS.items():
        if source is State.FAULT:
            assert command is Command.FAULT_RESET
        if target is State.OPERATION_ENABLED:
            assert source is State.SWITCHED_ON
    assert CONTROLWORD[Command.ENABLE_OPERATION] == 0x0F


# --- lifecycle ------------------------------------------------------------------------------
def test_lifecycle_logs_transitions_and_refuses_illegal_ones() -> None:
    life = Lifecycle("t")
    life.go(Phase.ACTIVE, 3, "enabled")
    life.go(Phase.STOPPING, 10, "tracking")
    life.go(Phase.FAULT, 20, "stop complete")
    assert life.active_cycle == 3
    assert [r["to"] for r in life.as_records()] == ["active", "stopping", "fault"]
    with pytest.raises(RuntimeError, match="fault -> active"):
        life.go(Phase.ACTIVE, 21, "no")


# --- monitor --------------------------------------------------------------------------------
def test_feedback_timeout_trips_after_the_configured_cycles_only() -> None:
    m = _monitor(feedback_timeout={"cycles": 3})
    m.feedback(0, 1, 3.5, 0.0)
    m.feedback(0, 2, 3.5, 0.0)
    assert m.end_of_cycle(0, {1, 2}, set(), {}) == []
    assert m.end_of_cycle(1, {1}, set(), {}) == []
    assert m.end_of_cycle(2, {1}, {2}, {}) == []
    trips = m.end_of_cycle(3, {1}, {2}, {})
    assert [(t.check, t.leg, t.reaction) for t in trips] == [("feedback_timeout", 2, "safe_stop")]
    assert "late for 3 consecutive cycles" in trips[0].message


def test_a_valid_feedback_resets_the_count() -> None:
    m = _monitor(feedback_timeout={"cycles": 2})
    assert m.end_of_cycle(0, {1}, set(), {}) == []
    m.feedback(1, 2, 3.5, 0.0)
    assert m.end_of_cycle(1, {1, 2}, set(), {}) == []
    assert m.end_of_cycle(2, {1}, set(), {}) == []


def test_windowed_counts_trip_at_the_count_within_the_window() -> None:
    m = _monitor(crc_failure={"count": 3, "window_cycles": 10})
    assert m.end_of_cycle(0, {1, 2}, set(), {"crc_failure": 1}) == []
    assert m.end_of_cycle(5, {1, 2}, set(), {"crc_failure": 1}) == []
    # the first event left the window: still two in it
    assert m.end_of_cycle(11, {1, 2}, set(), {"crc_failure": 1}) == []
    trips = m.end_of_cycle(12, {1, 2}, set(), {"crc_failure": 1})
    assert [t.check for t in trips] == ["crc_failure"]


def test_stroke_velocity_and_sensor_consistency() -> None:
    m = _monitor(stroke={"margin_m": 0.02}, velocity={"limit_m_s": 1.0})
    assert m.feedback(0, 1, 2.91, 0.0) is not None  # within the margin of the low end
    assert m.feedback(1, 1, 3.5, 1.5).check == "velocity"  # type: ignore[union-attr]
    m2 = _monitor(sensor={"tolerance_m": 5e-5, "cycles": 3})
    v = 0.2
    q = 3.5
    for k in range(10):  # consistent motion: no trip
        assert m2.feedback(k, 1, q + v * k * PERIOD_S, v) is None
    # stuck: the position stops changing while the velocity says 0.2 m/s
    stuck = q + v * 9 * PERIOD_S
    assert m2.feedback(10, 1, stuck, v) is None
    assert m2.feedback(11, 1, stuck, v) is None
    trip = m2.feedback(12, 1, stuck, v)
    assert trip is not None and trip.check == "sensor" and "3 cycles" in trip.message


def test_force_tracking_gains_and_non_finite() -> None:
    m = _monitor(force={"cycles": 2}, tracking={"limit_m": 0.01})
    assert m.command(0, 1, 60000.0, 3.5, 3.5) is None
    assert m.command(1, 1, -60000.0, 3.5, 3.5).check == "force"  # type: ignore[union-attr]
    assert m.command(2, 1, 0.0, 3.52, 3.5).check == "tracking"  # type: ignore[union-attr]
    trip = m.gains(3, 2, {"K_r_hat": 6e5, "D_G_hat": 1.0})
    assert trip is not None and trip.check == "gains" and "K_r_hat" in trip.message
    nan = m.gains(4, 2, {"D_M_hat": math.nan})
    assert nan is not None and nan.check == "non_finite" and nan.reaction == "quick_stop"
    assert m.counts["gains"] == 1


def test_monitor_config_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"monitor\.feedback_timeout\.cycles': value 0 is below"):
        _monitor(feedback_timeout={"cycles": 0})
    with pytest.raises(ConfigError, match=r"monitor\.tracking\.reaction': value 'panic' is not"):
        _monitor(tracking={"reaction": "panic"})
    with pytest.raises(ConfigError, match=r"monitor\.trakcing': .* not a known key"):
        _monitor(trakcing={})
    with pytest.raises(ConfigError, match=r"monitor\.velocity\.limit_m_s': value '1' must be a"):
        _monitor(velocity={"limit_m_s": "1"})


# --- safe stop ramp -------------------------------------------------------------------------
def test_ramp_stops_every_leg_at_the_same_time_within_the_deceleration() -> None:
    state = {1: (3.5, 0.3), 2: (3.6, -0.1)}
    ramp = Ramp.plan(100, PERIOD_S, state, 1.0)
    assert ramp.duration_s == pytest.approx(0.3)
    for leg, (q0, v0) in state.items():
        d0 = ramp.desired(leg, 100)
        assert (d0.q_m, d0.q_dot_m_s) == (q0, v0)
        assert abs(d0.q_ddot_m_s2) <= 1.0 + 1e-12
        end = ramp.desired(leg, ramp.end_cycle)
        assert end.q_dot_m_s == pytest.approx(0.0, abs=1e-12)
        assert end.q_m == pytest.approx(q0 + 0.5 * v0 * 0.3)
        # position is the integral of velocity (trapezoid, exact for a linear velocity)
        steps = [ramp.desired(leg, 100 + j) for j in range(301)]
        integral = sum(
            0.5 * (a.q_dot_m_s + b.q_dot_m_s) * PERIOD_S for a, b in itertools.pairwise(steps)
        )
        assert steps[-1].q_m - q0 == pytest.approx(integral, abs=1e-12)
    assert Ramp.plan(0, PERIOD_S, state, 1.0, duration_s=0.5).duration_s == 0.5


def test_safe_stop_config() -> None:
    assert load_config(None)["decel_m_s2"] == 2.0
    with pytest.raises(
        ConfigError, match=r"safe_stop\.decel_m_s2': value 0\.0 is below the minimum 0\.01"
    ):
        load_config({"decel_m_s2": 0.0})


def test_schema_fills_defaults_and_names_nested_fields() -> None:
    schema = {"a": Field(int, 1, minimum=0), "t": {"x": Field(float, maximum=2.0)}}
    assert validate({"t": {"x": 1}}, schema) == {"a": 1, "t": {"x": 1.0}}
    with pytest.raises(ConfigError, match=r"'t\.x': missing"):
        validate({}, schema)
    with pytest.raises(ConfigError, match=r"'t\.x': value 3\.0 is above the maximum 2"):
        validate({"t": {"x": 3.0}}, schema)
    with pytest.raises(ConfigError, match=r"'a': value True must be an integer"):
        validate({"a": True, "t": {"x": 1.0}}, schema)
