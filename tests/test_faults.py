"""Fault injection (plant_emulator/faults.py) and Plant.set_payload.

Bus faults run on python-can ``virtual`` buses (a unique channel per test, every bus closed):
a sender (or receiver) wrapped in :class:`FaultyBus`, and the other side's
:class:`~hil.protocol.codec.Decoder` judging what arrives.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import can
import can.interfaces.virtual as virtual
import numpy as np
import pytest

from hil.errors import ConfigError
from hil.platform.errors import ParameterError
from hil.platform.kinematics import rotation
from hil.platform.params import PlatformParams
from hil.protocol.cia402 import EmcyCode
from hil.protocol.codec import Decoded, Protocol, Reason, Rejected
from plant_emulator.faults import (
    BusFault,
    DriveFault,
    FaultPlan,
    FaultyBus,
    Kill,
    PayloadChange,
    SensorNoise,
    SensorStuck,
)
from plant_emulator.plant import Plant

PERIOD_S = 0.001
LEGS = (1, 2, 3, 4, 5, 6)


@pytest.fixture(scope="module")
def protocol() -> Protocol:
    return Protocol.load()


@pytest.fixture
def channel() -> Iterator[str]:
    name = f"faults-{uuid.uuid4().hex}"
    yield name
    assert name not in virtual.channels, f"a bus on virtual channel {name!r} was not shut down"


def open_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)


def plan_of(protocol: Protocol, *faults: dict[str, Any], seed: int = 7) -> FaultPlan:
    return FaultPlan.from_config(
        {"seed": seed, "fault": list(faults)}, period_s=PERIOD_S, protocol=protocol
    )


def feedback(protocol: Protocol, leg: int, cycle: int) -> can.Message:
    msg = protocol.encode_feedback(
        leg,
        position_m=2.5 + 0.001 * cycle,
        velocity_m_s=0.01 * leg,
        status=0x27,
        counter=cycle % 16,
        fd=True,
    )
    msg.timestamp = cycle * PERIOD_S
    return msg


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def cycle_of(msg: can.Message) -> int:
    return round(msg.timestamp / PERIOD_S)


def run_tx(
    protocol: Protocol,
    plan: FaultPlan,
    channel: str,
    cycles: int,
    *,
    legs: tuple[int, ...] = LEGS,
    release: bool = True,
) -> list[tuple[int, can.Message, Decoded | Rejected]]:
    """The emulator side sends feedback of ``legs`` for ``cycles`` cycles through the faulty
    bus; returns what a receiver gets: (cycle of arrival, frame, its Decoder's verdict)."""
    decoder = protocol.decoder()
    got: list[tuple[int, can.Message, Decoded | Rejected]] = []
    with FaultyBus(open_bus(channel), plan, PERIOD_S) as tx, open_bus(channel) as rx:
        for k in range(cycles):
            if release:
                tx.release_due(k)  # what plan.on_cycle does at SYNC k
            for leg in legs:
                tx.send(feedback(protocol, leg, k))
            got.extend((k, m, decoder.decode(m)) for m in drain(rx))
    return got


# --- configuration ------------------------------------------------------------------------
EVERY_KIND: list[dict[str, Any]] = [
    {"kind": "drop", "messages": ["FEEDBACK_FD_2"], "direction": "tx", "from_cycle": 3},
    {
        "kind": "delay",
        "messages": ["UNIT_{leg}"],
        "direction": "rx",
        "from_cycle": 1,
        "to_cycle": 9,
        "probability": 0.5,
        "delay_periods": 2,
    },
    {"kind": "duplicate", "messages": ["HEARTBEAT_{leg}"], "direction": "tx"},
    {"kind": "corrupt", "messages": ["SYNC_FD", "COMMAND_1"], "direction": "rx"},
    {"kind": "sensor_stuck", "leg": 2, "from_cycle": 10},
    {"kind": "sensor_noise", "leg": 3, "from_cycle": 0, "sigma_m": 1e-4, "sigma_m_s": 1e-3},
    {"kind": "drive_fault", "leg": 4, "cycle": 20, "code": "over_temperature"},
    {"kind": "payload", "cycle": 30, "mass_factor": 1.5},
    {"kind": "payload", "cycle": 31, "mass_kg": 2000, "scale_inertia": False},
    {"kind": "kill", "cycle": 40},
]


def test_config_builds_every_kind(protocol: Protocol) -> None:
    plan = plan_of(protocol, *EVERY_KIND)
    kinds = [type(f) for f in plan.faults]
    assert kinds == [BusFault] * 4 + [SensorStuck, SensorNoise, DriveFault] + [
        PayloadChange
    ] * 2 + [Kill]
    drop, delay = plan.faults[0], plan.faults[1]
    assert isinstance(drop, BusFault) and isinstance(delay, BusFault)
    assert drop.messages == ("FEEDBACK_FD_2",) and drop.to_cycle is None
    assert drop.probability == 1.0
    assert delay.messages == tuple(f"UNIT_{leg}" for leg in LEGS)
    assert delay.frame_ids == {protocol.message(f"UNIT_{leg}").frame_id for leg in LEGS}
    fault = plan.faults[6]
    assert isinstance(fault, DriveFault) and fault.code is EmcyCode.DRIVE_TEMPERATURE
    payload = plan.faults[8]
    assert isinstance(payload, PayloadChange) and payload.mass_kg == 2000.0
    assert payload.scale_inertia is False
    lines = plan.describe()
    assert len(lines) == len(EVERY_KIND) and lines[0].startswith("fault[0] drop: drop FEEDBACK")
    assert "2 period(s)" in lines[1] and "probability 0.5" in lines[1]
    assert set(plan.counters().values()) == {0} and plan.log == []


def test_config_defaults(protocol: Protocol) -> None:
    plan = FaultPlan.from_config(None, period_s=PERIOD_S, protocol=protocol)
    assert plan.faults == () and plan.seed == 0


OK_DROP = {"kind": "drop", "messages": ["FEEDBACK_1"], "direction": "tx"}


@pytest.mark.parametrize(
    ("faults", "field", "value", "limit"),
    [
        ([{**OK_DROP, "colour": "red"}], "faults.fault[0].colour", "'red'", "not a known key"),
        (
            [OK_DROP, OK_DROP, {**OK_DROP, "probability": 1.5}],
            "faults.fault[2].probability",
            "1.5",
            "above the maximum 1",
        ),
        ([{**OK_DROP, "probability": 0}], "faults.fault[0].probability", "0.0", "must be > 0"),
        ([{**OK_DROP, "probability": "1"}], "faults.fault[0].probability", "'1'", "a number"),
        (
            [{**OK_DROP, "messages": ["FEEDBACK_1", "FEEDBACK_9"]}],
            "faults.fault[0].messages[1]",
            "'FEEDBACK_9'",
            "names no message of the DBC",
        ),
        (
            [{**OK_DROP, "messages": ["FEEDBACK_{side}"]}],
            "faults.fault[0].messages[0]",
            "'FEEDBACK_{side}'",
            "names no message",
        ),
        ([{**OK_DROP, "messages": []}], "faults.fault[0].messages", "[]", "at least one"),
        ([{**OK_DROP, "messages": "FEEDBACK_1"}], "faults.fault[0].messages", "", "a list"),
        ([{**OK_DROP, "messages": [3]}], "faults.fault[0].messages[0]", "3", "a string"),
        (
            [{**OK_DROP, "messages": ["COMMAND_{leg}"]}],
            "faults.fault[0].messages[0]",
            "'COMMAND_{leg}'",
            "the emulator never sends COMMAND_1",
        ),
        (
            [{**OK_DROP, "direction": "rx"}],
            "faults.fault[0].messages[0]",
            "'FEEDBACK_1'",
            "sent by the emulator itself",
        ),
        ([{**OK_DROP, "direction": "up"}], "faults.fault[0].direction", "'up'", "not one of"),
        ([{**OK_DROP, "from_cycle": -1}], "faults.fault[0].from_cycle", "-1", "below the min"),
        ([{**OK_DROP, "from_cycle": 1.0}], "faults.fault[0].from_cycle", "1.0", "an integer"),
        (
            [{**OK_DROP, "from_cycle": 5, "to_cycle": 4}],
            "faults.fault[0].to_cycle",
            "4",
            "must be >= from_cycle: got 4 < 5",
        ),
        ([{**OK_DROP, "kind": "delay"}], "faults.fault[0].delay_periods", "", "missing"),
        (
            [{**OK_DROP, "kind": "delay", "delay_periods": 0}],
            "faults.fault[0].delay_periods",
            "0",
            "below the minimum 1",
        ),
        ([{**OK_DROP, "delay_periods": 2}], "faults.fault[0].delay_periods", "2", "not a known"),
        ([{"messages": ["FEEDBACK_1"]}], "faults.fault[0].kind", "", "missing"),
        ([{"kind": "explode"}], "faults.fault[0].kind", "'explode'", "not one of"),
        (["drop"], "faults.fault[0]", "'drop'", "must be a table"),
        ([{"kind": "sensor_stuck", "leg": 7}], "faults.fault[0].leg", "7", "DBC's legs"),
        ([{"kind": "sensor_stuck"}], "faults.fault[0].leg", "", "missing"),
        ([{"kind": "sensor_noise", "leg": 1}], "faults.fault[0].sigma_m", "0.0", "both 0"),
        (
            [{"kind": "sensor_noise", "leg": 1, "sigma_m": -1e-3}],
            "faults.fault[0].sigma_m",
            "-0.001",
            "below the minimum",
        ),
        (
            [{"kind": "drive_fault", "leg": 1, "cycle": 3, "code": "smoke"}],
            "faults.fault[0].code",
            "'smoke'",
            "not one of",
        ),
        (
            [{"kind": "drive_fault", "leg": 1, "code": "sensor"}],
            "faults.fault[0].cycle",
            "",
            "miss",
        ),
        ([{"kind": "payload", "cycle": 3}], "faults.fault[0].mass_kg", "None", "exactly one"),
        (
            [{"kind": "payload", "cycle": 3, "mass_kg": 10.0, "mass_factor": 2.0}],
            "faults.fault[0].mass_kg",
            "10.0",
            "exactly one",
        ),
        (
            [{"kind": "payload", "cycle": 3, "mass_kg": 0}],
            "faults.fault[0].mass_kg",
            "0.0",
            "below the minimum 0.001",
        ),
        ([{"kind": "kill", "cycle": -2}], "faults.fault[0].cycle", "-2", "below the minimum"),
        ([{"kind": "kill", "cycle": 2, "leg": 1}], "faults.fault[0].leg", "1", "not a known key"),
    ],
)
def test_config_refusals_name_field_value_and_limit(
    protocol: Protocol, faults: list[Any], field: str, value: str, limit: str
) -> None:
    with pytest.raises(ConfigError) as info:
        FaultPlan.from_config({"seed": 1, "fault": faults}, period_s=PERIOD_S, protocol=protocol)
    text = str(info.value)
    assert f"'{field}'" in text and value in text and limit in text, text


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"seed": -1}, "faults.seed"),
        ({"seed": "7"}, "faults.seed"),
        ({"faults": []}, "faults.faults"),
        ({"fault": {"kind": "kill"}}, "faults.fault"),
    ],
)
def test_config_refuses_bad_top_level(
    protocol: Protocol, table: dict[str, Any], field: str
) -> None:
    with pytest.raises(ConfigError, match=f"'{field}'"):
        FaultPlan.from_config(table, period_s=PERIOD_S, protocol=protocol)


def test_config_refuses_a_bad_period(protocol: Protocol) -> None:
    with pytest.raises(ConfigError, match="period_s"):
        FaultPlan.from_config({}, period_s=0.0, protocol=protocol)


# --- bus faults, tx -------------------------------------------------------------------------
def test_untouched_frames_pass_unchanged(protocol: Protocol, channel: str) -> None:
    plan = plan_of(protocol, {**OK_DROP, "messages": ["FEEDBACK_FD_6"], "from_cycle": 100})
    got = run_tx(protocol, plan, channel, 5, legs=(1, 6))
    assert [(k, m.arbitration_id) for k, m, _ in got] == [
        (k, protocol.message(f"FEEDBACK_FD_{leg}").frame_id) for k in range(5) for leg in (1, 6)
    ]
    assert all(isinstance(v, Decoded) and v.lost == 0 for _, _, v in got)
    assert [bytes(m.data) for _, m, _ in got] == [
        bytes(feedback(protocol, leg, k).data) for k in range(5) for leg in (1, 6)
    ]
    assert plan.log == [] and plan.counts == [0]


def test_drop_removes_exactly_the_frames_in_the_window(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "drop",
            "messages": ["FEEDBACK_FD_2"],
            "direction": "tx",
            "from_cycle": 3,
            "to_cycle": 5,
        },
    )
    got = run_tx(protocol, plan, channel, 10)
    seen = {(cycle_of(m), protocol.by_id(m.arbitration_id).name) for _, m, _ in got}  # type: ignore[union-attr]
    sent = {(k, f"FEEDBACK_FD_{leg}") for k in range(10) for leg in LEGS}
    assert sent - seen == {(3, "FEEDBACK_FD_2"), (4, "FEEDBACK_FD_2"), (5, "FEEDBACK_FD_2")}
    assert len(got) == len(sent) - 3
    assert plan.counts == [3]
    assert [c for c, _ in plan.log] == [3, 4, 5]
    # the receiver sees the gap: 3 frames lost is more than the 2 tolerated (counter jump)
    after = [v for _, m, v in got if m.arbitration_id == 0x282 and cycle_of(m) == 6]
    assert isinstance(after[0], Rejected) and after[0].reason is Reason.COUNTER_JUMP


def test_drop_with_probability_loses_about_that_share(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {"kind": "drop", "messages": ["FEEDBACK_FD_{leg}"], "direction": "tx", "probability": 0.25},
    )
    got = run_tx(protocol, plan, channel, 200)
    lost = 1200 - len(got)
    assert lost == plan.counts[0]
    assert 0.2 < lost / 1200 < 0.3


@pytest.mark.parametrize("release", [True, False], ids=["release_due", "next-send"])
def test_delay_two_periods_arrives_late_and_is_rejected_stale(
    protocol: Protocol, channel: str, release: bool
) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "delay",
            "messages": ["FEEDBACK_FD_1"],
            "direction": "tx",
            "from_cycle": 4,
            "to_cycle": 4,
            "delay_periods": 2,
        },
    )
    got = run_tx(protocol, plan, channel, 8, legs=(1,), release=release)
    arrivals = [(k, cycle_of(m), m.data[1] & 0xF, v) for k, m, v in got]
    # cycles 0..3 on time; nothing at 4; 5 on time with one frame counted lost; at 6 the
    # delayed frame of cycle 4 (counter 4) comes first, stamped 6, and is stale; then 6
    assert [(k, stamp) for k, stamp, _, _ in arrivals] == [
        (0, 0),
        (1, 1),
        (2, 2),
        (3, 3),
        (5, 5),
        (6, 6),
        (6, 6),
        (7, 7),
    ]
    late = got[5]
    assert late[1].data == feedback(protocol, 1, 4).data  # the original payload, late
    assert isinstance(late[2], Rejected) and late[2].reason is Reason.STALE
    on_time_5 = got[4][2]
    assert isinstance(on_time_5, Decoded) and on_time_5.lost == 1
    assert isinstance(got[6][2], Decoded) and got[6][2].lost == 0
    assert plan.counts == [1]
    assert [text.split(":")[0] for _, text in plan.log] == [
        "fault[0] delay",
        "delayed frame released",
    ]
    assert [c for c, _ in plan.log] == [4, 6]


def test_delay_one_period_is_accepted_but_a_period_late(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "delay",
            "messages": ["FEEDBACK_FD_3"],
            "direction": "tx",
            "from_cycle": 2,
            "to_cycle": 2,
            "delay_periods": 1,
        },
    )
    got = run_tx(protocol, plan, channel, 4, legs=(3,))
    # nothing at cycle 2; at 3 the late frame of cycle 2 first, then cycle 3's own
    assert [(k, cycle_of(m)) for k, m, _ in got] == [(0, 0), (1, 1), (3, 3), (3, 3)]
    late, own = got[2], got[3]
    assert late[1].data == feedback(protocol, 3, 2).data and late[1].timestamp == 3 * PERIOD_S
    assert isinstance(late[2], Decoded) and late[2].counter == 2  # in order: accepted, late
    assert isinstance(own[2], Decoded) and own[2].counter == 3 and own[2].lost == 0


def test_delayed_frames_never_released_are_logged_at_shutdown(
    protocol: Protocol, channel: str
) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "delay",
            "messages": ["FEEDBACK_FD_1"],
            "direction": "tx",
            "from_cycle": 2,
            "delay_periods": 5,
        },
    )
    got = run_tx(protocol, plan, channel, 4, legs=(1,))
    assert [cycle_of(m) for _, m, _ in got] == [0, 1]
    assert plan.log[-1] == (3, "2 delayed frame(s) never released (bus shut down)")


def test_duplicate_second_copy_is_rejected_stale(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "duplicate",
            "messages": ["FEEDBACK_FD_{leg}"],
            "direction": "tx",
            "from_cycle": 2,
            "to_cycle": 2,
        },
    )
    got = run_tx(protocol, plan, channel, 4, legs=(1, 2))
    at_2 = [(m.arbitration_id, v) for k, m, v in got if k == 2]
    assert [fid for fid, _ in at_2] == [0x281, 0x281, 0x282, 0x282]  # back to back
    for first, second in (at_2[0:2], at_2[2:4]):
        assert isinstance(first[1], Decoded)
        assert isinstance(second[1], Rejected) and second[1].reason is Reason.STALE
    assert all(isinstance(v, Decoded) for k, _, v in got if k != 2)
    assert plan.counts == [2]


def test_corrupt_flips_one_bit_and_is_rejected_bad_crc(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {"kind": "corrupt", "messages": ["FEEDBACK_FD_5"], "direction": "tx", "from_cycle": 1},
    )
    decoder = protocol.decoder()
    with FaultyBus(open_bus(channel), plan) as tx, open_bus(channel) as rx:
        for k in range(30):
            original = feedback(protocol, 5, k)
            before = bytes(original.data)
            tx.send(original)
            assert bytes(original.data) == before  # the caller's frame is not touched
            (got,) = drain(rx)
            flipped = int.from_bytes(got.data, "little") ^ int.from_bytes(before, "little")
            verdict = decoder.decode(got)
            if k == 0:
                assert flipped == 0 and isinstance(verdict, Decoded)
            else:
                assert bin(flipped).count("1") == 1
                assert isinstance(verdict, Rejected) and verdict.reason is Reason.BAD_CRC
    assert plan.counts == [29]
    bits = {int(text.rsplit("bit ", 1)[1].split()[0]) for _, text in plan.log}
    assert len(bits) > 10  # a seeded random bit, not always the same one


def _mixed_plan(protocol: Protocol, seed: int) -> FaultPlan:
    return plan_of(
        protocol,
        {"kind": "drop", "messages": ["FEEDBACK_FD_{leg}"], "direction": "tx", "probability": 0.2},
        {
            "kind": "corrupt",
            "messages": ["FEEDBACK_FD_{leg}"],
            "direction": "tx",
            "probability": 0.2,
        },
        {
            "kind": "duplicate",
            "messages": ["FEEDBACK_FD_1", "FEEDBACK_FD_2"],
            "direction": "tx",
            "probability": 0.3,
        },
        {
            "kind": "delay",
            "messages": ["FEEDBACK_FD_3"],
            "direction": "tx",
            "probability": 0.3,
            "delay_periods": 3,
        },
        seed=seed,
    )


def test_same_seed_same_faults_other_seed_other_faults(protocol: Protocol) -> None:
    def run(seed: int) -> tuple[list[tuple[int, str]], list[tuple[int, int, bytes]]]:
        plan = _mixed_plan(protocol, seed)
        channel = f"faults-{uuid.uuid4().hex}"
        got = run_tx(protocol, plan, channel, 60)
        assert channel not in virtual.channels
        return plan.log, [(k, m.arbitration_id, bytes(m.data)) for k, m, _ in got]

    log_a, frames_a = run(7)
    log_b, frames_b = run(7)
    log_c, frames_c = run(8)
    assert len(log_a) > 50
    assert log_a == log_b and frames_a == frames_b
    assert log_a != log_c and frames_a != frames_c


# --- bus faults, rx ------------------------------------------------------------------------
def command(protocol: Protocol, leg: int, cycle: int) -> can.Message:
    msg = protocol.encode_unit_frame(
        leg,
        force_n=100.0 * leg,
        controlword=0x0F,
        mode=10,
        c_dq=0.0,
        c_dq_rate=0.0,
        counter=cycle % 16,
    )
    msg.timestamp = cycle * PERIOD_S
    return msg


def run_rx(protocol: Protocol, plan: FaultPlan, channel: str, cycles: int) -> list[list[str]]:
    """A controller sends UNIT_1..3 each cycle; per cycle, what the faulty receiver returns."""
    out: list[list[str]] = []
    with open_bus(channel) as controller, FaultyBus(open_bus(channel), plan) as emulator:
        for k in range(cycles):
            for leg in (1, 2, 3):
                controller.send(command(protocol, leg, k))
            out.append(
                [
                    f"{protocol.by_id(m.arbitration_id).name}@{cycle_of(m)}"  # type: ignore[union-attr]
                    f"#{m.data[1] & 0xF}"
                    for m in drain(emulator)
                ]
            )
    return out


def test_rx_drop_does_not_end_a_drain_early(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "drop",
            "messages": ["UNIT_1", "UNIT_2"],
            "direction": "rx",
            "from_cycle": 1,
            "to_cycle": 1,
        },
    )
    assert run_rx(protocol, plan, channel, 3) == [
        ["UNIT_1@0#0", "UNIT_2@0#0", "UNIT_3@0#0"],
        ["UNIT_3@1#1"],
        ["UNIT_1@2#2", "UNIT_2@2#2", "UNIT_3@2#2"],
    ]


def test_rx_delay_and_duplicate(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "delay",
            "messages": ["UNIT_1", "UNIT_2"],
            "direction": "rx",
            "from_cycle": 1,
            "to_cycle": 1,
            "delay_periods": 1,
        },
        {
            "kind": "duplicate",
            "messages": ["UNIT_3"],
            "direction": "rx",
            "from_cycle": 2,
            "to_cycle": 2,
        },
    )
    # the delayed frames of cycle 1 are returned first thing at cycle 2 (in arrival order,
    # stamped 2), before the frame of cycle 2 that released them
    assert run_rx(protocol, plan, channel, 3) == [
        ["UNIT_1@0#0", "UNIT_2@0#0", "UNIT_3@0#0"],
        ["UNIT_3@1#1"],
        [
            "UNIT_1@2#1",
            "UNIT_2@2#1",
            "UNIT_1@2#2",
            "UNIT_2@2#2",
            "UNIT_3@2#2",
            "UNIT_3@2#2",
        ],
    ]
    assert plan.counts == [2, 1]


def test_rx_corrupt_reaches_the_node_as_bad_crc(protocol: Protocol, channel: str) -> None:
    plan = plan_of(
        protocol, {"kind": "corrupt", "messages": ["SYNC_FD"], "direction": "rx", "from_cycle": 0}
    )
    decoder = protocol.decoder()
    with open_bus(channel) as controller, FaultyBus(open_bus(channel), plan) as emulator:
        sync = protocol.encode_sync(0, fd=True)
        controller.send(sync)
        (got,) = drain(emulator)
    verdict = decoder.decode(got)
    assert isinstance(verdict, Rejected) and verdict.reason is Reason.BAD_CRC


def test_faulty_bus_lifecycle_and_filters(protocol: Protocol, channel: str) -> None:
    plan = plan_of(protocol)
    filters = [{"can_id": 0x281, "can_mask": 0x7FF, "extended": False}]
    inner = can.Bus(interface="virtual", channel=channel, can_filters=filters)
    bus = FaultyBus(inner, plan)
    try:
        assert isinstance(bus, can.BusABC) and bus.wrapped is inner
        assert inner.filters == filters  # the wrapper passes the filters down
        with open_bus(channel) as other:
            other.send(feedback(protocol, 1, 0))
            other.send(feedback(protocol, 2, 0))
            got = bus.recv(timeout=0)
            assert got is not None and got.arbitration_id == 0x281
            assert bus.recv(timeout=0) is None  # 0x282 filtered out (as by the bare bus)
    finally:
        bus.shutdown()
    bus.shutdown()  # twice is fine
    with pytest.raises(can.CanOperationError):
        inner.send(feedback(protocol, 1, 0))  # the wrapped bus is closed with it


def test_faulty_bus_refuses_another_period(protocol: Protocol, channel: str) -> None:
    with open_bus(channel) as inner, pytest.raises(ConfigError, match="period_s"):
        FaultyBus(inner, plan_of(protocol), period_s=0.002)


# --- sensor faults ---------------------------------------------------------------------------
def test_sensor_stuck_freezes_one_leg_from_its_cycle(protocol: Protocol) -> None:
    plan = plan_of(protocol, {"kind": "sensor_stuck", "leg": 2, "from_cycle": 3, "to_cycle": 6})
    for k in range(10):
        pos = 2.5 + 0.01 * k + np.arange(6.0)
        vel = 0.1 * k + np.arange(6.0)
        pos_in, vel_in = pos.copy(), vel.copy()
        p, v = plan.feedback_filter(k, pos, vel)
        assert np.array_equal(pos, pos_in) and np.array_equal(vel, vel_in)  # inputs untouched
        others = [0, 2, 3, 4, 5]
        assert np.array_equal(p[others], pos[others]) and np.array_equal(v[others], vel[others])
        if 3 <= k <= 6:
            assert (p[1], v[1]) == (2.5 + 0.03 + 1.0, 0.3 + 1.0)
        else:
            assert (p[1], v[1]) == (pos[1], vel[1])
    assert plan.counts == [4]
    assert [c for c, _ in plan.log] == [3, 7]


def test_sensor_noise_is_seeded_gaussian_on_one_leg(protocol: Protocol) -> None:
    noise = {
        "kind": "sensor_noise",
        "leg": 4,
        "from_cycle": 100,
        "sigma_m": 1e-4,
        "sigma_m_s": 2e-3,
    }

    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        plan = plan_of(protocol, noise, seed=seed)
        pos, vel = np.full(6, 2.5), np.zeros(6)
        out = [plan.feedback_filter(k, pos, vel) for k in range(4100)]
        p = np.array([o[0] for o in out]) - pos
        v = np.array([o[1] for o in out]) - vel
        assert not np.any(p[:, [0, 1, 2, 4, 5]]) and not np.any(v[:, [0, 1, 2, 4, 5]])
        assert not np.any(p[:100]) and not np.any(v[:100])
        assert plan.counts == [4000]
        return p[100:, 3], v[100:, 3]

    dp, dv = run(7)
    assert np.std(dp) == pytest.approx(1e-4, rel=0.05) and abs(np.mean(dp)) < 1e-5
    assert np.std(dv) == pytest.approx(2e-3, rel=0.05) and abs(np.mean(dv)) < 2e-4
    assert abs(np.corrcoef(dp, dv)[0, 1]) < 0.1
    again = run(7)
    assert np.array_equal(dp, again[0]) and np.array_equal(dv, again[1])
    assert not np.array_equal(dp, run(8)[0])


def test_feedback_filter_refuses_a_wrong_shape(protocol: Protocol) -> None:
    plan = plan_of(protocol)
    with pytest.raises(ValueError, match="expected 6"):
        plan.feedback_filter(0, np.zeros(3), np.zeros(3))


# --- events ---------------------------------------------------------------------------------
class FakeNode:
    """Stands in for EmulatorNode in the on_cycle dispatch test only (a real Plant inside)."""

    def __init__(self, plant: Plant) -> None:
        self.driven = SimpleNamespace(plant=plant)
        self.calls: list[tuple[Any, ...]] = []

    def inject_drive_fault(self, leg: int, code: EmcyCode) -> None:
        self.calls.append(("fault", leg, code))

    def kill(self) -> None:
        self.calls.append(("kill",))


def test_events_fire_once_at_their_cycle(protocol: Protocol, params: PlatformParams) -> None:
    plan = plan_of(
        protocol,
        {"kind": "drive_fault", "leg": 3, "cycle": 5, "code": "over_current"},
        {"kind": "payload", "cycle": 2, "mass_factor": 2.0},
        {"kind": "drive_fault", "leg": 6, "cycle": 6, "code": "sensor"},
        {"kind": "payload", "cycle": 6, "mass_kg": 1000.0, "scale_inertia": False},
        {"kind": "kill", "cycle": 9},
        {"kind": "drive_fault", "leg": 1, "cycle": 9, "code": "over_temperature"},
    )
    plant = Plant(params)
    node = FakeNode(plant)
    m0 = params.platform_mass_kg
    inertia0 = np.array(params.platform_inertia_kg_m2)
    masses = {}
    for k in (0, 1, 2, 3, 4, 7, 8, 9, 10):  # SYNCs 5 and 6 lost: their events fire at 7
        plan.on_cycle(k, node)
        masses[k] = plant.params.platform_mass_kg
    assert masses[1] == m0 and masses[2] == 2 * m0 and masses[4] == 2 * m0
    assert masses[7] == 1000.0
    assert np.allclose(plant.params.platform_inertia_kg_m2, 2 * inertia0)  # kept at cycle 6
    assert node.calls == [
        ("fault", 3, EmcyCode.OVER_CURRENT),
        ("fault", 6, EmcyCode.SENSOR),
        ("kill",),  # the emulator is dead: the drive fault of the same cycle never happens
    ]
    assert [c for c, _ in plan.log] == [2, 7, 7, 7, 9]
    assert plan.counts == [1, 1, 1, 1, 1, 0]


def test_on_cycle_releases_delayed_frames_before_the_node_sends(
    protocol: Protocol, channel: str, params: PlatformParams
) -> None:
    plan = plan_of(
        protocol,
        {
            "kind": "delay",
            "messages": ["FEEDBACK_FD_1"],
            "direction": "tx",
            "from_cycle": 0,
            "to_cycle": 0,
            "delay_periods": 3,
        },
    )
    node = FakeNode(Plant(params))
    with FaultyBus(open_bus(channel), plan) as tx, open_bus(channel) as rx:
        tx.send(feedback(protocol, 1, 0))
        for k in (1, 2):
            plan.on_cycle(k, node)
        assert drain(rx) == [] and tx.held == 1
        plan.on_cycle(3, node)
        (late,) = drain(rx)
        assert late.timestamp == 3 * PERIOD_S and late.data == feedback(protocol, 1, 0).data
        assert tx.held == 0


# --- Plant.set_payload -----------------------------------------------------------------------
def _platform_wrench(params: PlatformParams, pose: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Force and moment (about the centre of mass) of leg forces f on the platform, written
    out independently: along each leg's unit vector, applied at its top joint."""
    rot = rotation(pose[3:])
    arms = params.top_joints_m @ rot.T
    legs = pose[:3] + arms - params.base_joints_m
    n = legs / np.linalg.norm(legs, axis=1)[:, None]
    force = (f[:, None] * n).sum(axis=0)
    moment = np.cross(arms, f[:, None] * n).sum(axis=0)
    return np.concatenate([force, moment])


@pytest.mark.parametrize("scale_inertia", [True, False])
def test_set_payload_extra_weight_is_carried_by_the_legs(
    params: PlatformParams, scale_inertia: bool
) -> None:
    """Statics: the extra leg forces after a mass change carry exactly the extra weight
    (resultant -dm*g, no moment about the centre of mass), at a tilted, moving pose."""
    pose = np.asarray(params.home_pose, dtype=float) + np.array(
        [0.05, -0.03, 0.1, 0.04, -0.03, 0.02]
    )
    twist = np.array([0.01, 0.02, -0.01, 0.001, 0.002, 0.003])
    plant = Plant(params, pose=pose, twist=twist)
    f0 = plant.equilibrium_forces()
    for new_mass in (params.platform_mass_kg * 1.7, params.platform_mass_kg * 0.4, 2500):
        plant.set_payload(new_mass, scale_inertia=scale_inertia)
        assert np.array_equal(plant.pose, pose) and np.array_equal(plant.twist, twist)
        assert plant.params.platform_mass_kg == new_mass
        df = plant.equilibrium_forces() - f0
        dm = new_mass - params.platform_mass_kg
        wrench = _platform_wrench(params, pose, df)
        expected = np.concatenate([-dm * np.asarray(params.gravity_m_s2), np.zeros(3)])
        assert np.allclose(wrench, expected, atol=1e-6 * abs(dm) * 9.81)
        ratio = new_mass / params.platform_mass_kg if scale_inertia else 1.0
        assert np.allclose(
            plant.params.platform_inertia_kg_m2, ratio * params.platform_inertia_kg_m2
        )
        assert np.allclose(plant.dynamics.inertia_body, ratio * params.platform_inertia_kg_m2)
    # and the original parameters are not modified
    assert params.platform_mass_kg == Plant(params).params.platform_mass_kg


def test_set_payload_reaches_the_integrator(params: PlatformParams) -> None:
    """The compiled kernel uses the new mass: the new equilibrium holds, the old one sinks."""
    held = Plant(params)
    held.set_payload(2 * params.platform_mass_kg)
    f_new = held.equilibrium_forces()
    sinking = Plant(params)
    f_old = sinking.equilibrium_forces()
    sinking.set_payload(2 * params.platform_mass_kg)
    for _ in range(100):
        held.step(f_new, 1e-3)
        sinking.step(f_old, 1e-3)
    home = np.asarray(params.home_pose)
    assert np.abs(held.pose - home).max() < 1e-7
    # the extra weight m*g pulls the platform down by about g*t^2/2 / 2 (half the force, twice
    # the mass, plus leg inertia): clearly below home, and falling
    assert sinking.pose[2] < home[2] - 5e-3 and sinking.twist[2] < -0.1


@pytest.mark.parametrize("bad", [0.0, -10.0, float("nan"), float("inf"), True, "1000"])
def test_set_payload_refuses_a_bad_mass(params: PlatformParams, bad: Any) -> None:
    plant = Plant(params)
    with pytest.raises(ParameterError) as info:
        plant.set_payload(bad)
    text = str(info.value)
    assert "platform.mass_kg" in text and repr(bad) in text and "> 0" in text
    assert plant.params.platform_mass_kg == params.platform_mass_kg
