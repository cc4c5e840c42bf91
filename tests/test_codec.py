"""Codec: fast path == cantools, round trips over every range and edge, and every rejection."""

import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can
import cantools.database.can as cdb
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import EncodeError, HilError
from hil.protocol.codec import Decoded, Decoder, Protocol, Reason, Rejected, default_dbc_path
from hil.protocol.e2e import e2e_crc
from hil.protocol.layout import MessageLayout, Number, SignalLayout, pack, unpack

PROTOCOL = Protocol.load()
DBC_PATH = default_dbc_path()
DB = PROTOCOL.database
MESSAGES = PROTOCOL.messages


def cantools_message(layout: MessageLayout) -> cdb.Message:
    return DB.get_message_by_name(layout.name)


def physical(sig: SignalLayout, raw: int) -> Number:
    return raw * sig.scale + sig.offset


def edge_raws(sig: SignalLayout) -> list[int]:
    """min, one step above, zero (if in range), one step below max, max -- in raw counts."""
    raws = {sig.raw_min, sig.raw_min + 1, sig.raw_max - 1, sig.raw_max}
    zero = sig.to_raw(0)
    if sig.raw_min <= zero <= sig.raw_max:
        raws.add(zero)
    return sorted(r for r in raws if sig.raw_min <= r <= sig.raw_max)


def values_at(layout: MessageLayout, raws: Mapping[str, int]) -> dict[str, Number]:
    values = {}
    for name in layout.signal_names:
        sig = layout.signal(name)
        raw = raws.get(name, max(sig.raw_min, min(sig.raw_max, sig.to_raw(0))))
        values[name] = physical(sig, raw)
    return values


def check_against_cantools(layout: MessageLayout, values: Mapping[str, Number]) -> None:
    msg = PROTOCOL.encode(layout.name, values)
    reference = cantools_message(layout)
    data = bytes(msg.data)
    # fast path bytes == cantools' encode of the same values (with the CRC we computed)
    full = dict(values)
    if layout.is_e2e:
        full["crc"] = data[layout.crc_index or 0]
    assert data == reference.encode(full, strict=True)
    # and the generic table-driven packer agrees
    assert bytes(pack(layout, values)) == data
    # decode == cantools' decode, value and type
    expected = reference.decode(data, decode_choices=False)
    assert isinstance(expected, dict)
    expected.pop("crc", None)
    result = PROTOCOL.decoder().decode(msg)
    assert isinstance(result, Decoded), str(result)
    assert result.values == expected
    assert {k: type(v) for k, v in result.values.items()} == {
        k: type(v) for k, v in expected.items()
    }
    assert unpack(layout, data) == (expected, None)
    # physical round trip: within half a step
    for name, value in values.items():
        sig = layout.signal(name)
        assert abs(result.values[name] - value) <= abs(sig.scale) / 2 + 1e-12


@pytest.mark.parametrize("layout", MESSAGES, ids=lambda lay: lay.name)
def test_edges_of_every_signal_match_cantools(layout: MessageLayout) -> None:
    for name in layout.signal_names:
        for raw in edge_raws(layout.signal(name)):
            check_against_cantools(layout, values_at(layout, {name: raw}))


@st.composite
def message_and_values(draw: st.DrawFn) -> tuple[MessageLayout, dict[str, Number]]:
    layout = draw(st.sampled_from(MESSAGES))
    values: dict[str, Number] = {}
    for name in layout.signal_names:
        sig = layout.signal(name)
        if sig.scale == 1 and sig.offset == 0:
            values[name] = draw(st.integers(sig.raw_min, sig.raw_max))
        else:
            values[name] = draw(
                st.one_of(
                    st.integers(sig.raw_min, sig.raw_max).map(functools.partial(physical, sig)),
                    st.floats(float(sig.minimum), float(sig.maximum)),
                )
            )
    return layout, values


@settings(max_examples=400)
@given(message_and_values())
def test_random_values_match_cantools(case: tuple[MessageLayout, dict[str, Number]]) -> None:
    layout, values = case
    check_against_cantools(layout, values)


def test_crc_in_encoded_frame_uses_the_dbc_data_id() -> None:
    msg = PROTOCOL.encode_feedback(3, position_m=3.5, velocity_m_s=0.25, status=0x27, counter=5)
    layout = PROTOCOL.message("FEEDBACK_3")
    assert layout.data_id == 0x1000 + 0x183
    assert msg.data[0] == e2e_crc(0x1183, msg.data)


def accept(decoder: Decoder, msg: can.Message) -> Decoded:
    result = decoder.decode(msg)
    assert isinstance(result, Decoded), str(result)
    assert result.ok
    return result


def test_typed_encoders() -> None:
    decoder = PROTOCOL.decoder()
    frames = [
        PROTOCOL.encode_sync(70_001),
        PROTOCOL.encode_sync(5, fd=True),
        PROTOCOL.encode_feedback(1, position_m=3.1538, velocity_m_s=-0.5, status=0x27, counter=0),
        PROTOCOL.encode_feedback(
            2, position_m=2.9, velocity_m_s=1.0, status=0x08, counter=0, fd=True
        ),
        PROTOCOL.encode_command(3, force_n=-4079.25, controlword=0x0F, mode=10, counter=0),
        PROTOCOL.encode_exchange(4, c_dq=1.5e-4, c_dq_rate=-0.02, counter=0),
        PROTOCOL.encode_unit_frame(
            5, force_n=50_000.0, controlword=0x0F, mode=10, c_dq=-0.5, c_dq_rate=5.0, counter=0
        ),
        PROTOCOL.encode_heartbeat(6, state=0x05),
    ]
    results = [accept(decoder, frame) for frame in frames]
    sync, sync_fd, fb, fb_fd, cmd, xchg, unit, hb = results
    # the CiA 301 counter: 70001 mod 240 + 1 = 162; the alive counter 70001 mod 16 = 1
    assert (sync.name, sync["cycle_counter"], sync["alive_counter"]) == ("SYNC", 162, 1)
    assert (sync_fd.name, sync_fd.counter) == ("SYNC_FD", 5)
    assert fb.leg == 1 and fb["position_m"] == pytest.approx(3.1538, abs=5e-7)
    assert fb_fd.name == "FEEDBACK_FD_2" and frames[3].is_fd and frames[3].bitrate_switch
    assert cmd["force_n"] == pytest.approx(-4079.25) and cmd["mode"] == 10
    assert xchg["c_dq"] == pytest.approx(1.5e-4, abs=5e-8)
    assert unit.name == "UNIT_5" and len(frames[6].data) == 12 and frames[6].is_fd
    assert (unit["c_dq"], unit["c_dq_rate"]) == (pytest.approx(-0.5), pytest.approx(5.0))
    assert hb.name == "HEARTBEAT_6" and hb["state"] == 5 and hb.counter is None
    assert not frames[0].is_fd and not frames[0].is_extended_id
    assert decoder.accepted == len(frames) and sum(decoder.rejections.values()) == 0


def test_typed_encoders_follow_signal_names_not_dbc_order(tmp_path: Path) -> None:
    text = DBC_PATH.read_text(encoding="ascii")
    moved = (
        text.replace("SG_ status : 12|8@1+", "SG_ status : 54|8@1+")
        .replace("SG_ position_m : 20|22@1+", "SG_ position_m : 12|22@1+")
        .replace("SG_ velocity_m_s : 42|20@1-", "SG_ velocity_m_s : 34|20@1-")
    )
    path = tmp_path / "moved.dbc"
    path.write_text(moved, encoding="ascii")
    other = Protocol.load(path, check_contract=False)
    layout = other.message("FEEDBACK_1")
    assert layout.signal_names == ("alive_counter", "position_m", "velocity_m_s", "status")
    msg = other.encode_feedback(1, position_m=3.3, velocity_m_s=-1.25, status=0x27, counter=2)
    values: dict[str, float] = {"crc": msg.data[0], "alive_counter": 2, "status": 0x27}
    values |= {"position_m": 3.3, "velocity_m_s": -1.25}
    assert bytes(msg.data) == other.database.get_message_by_name("FEEDBACK_1").encode(values)


# --- encode errors ------------------------------------------------------------------------------
def test_out_of_range_command_raises_with_message_signal_value_and_limit() -> None:
    with pytest.raises(EncodeError) as info:
        PROTOCOL.encode_command(1, force_n=60_000.5, controlword=0x0F, mode=10, counter=0)
    text = str(info.value)
    assert "COMMAND_1" in text and "0x201" in text and "force_n" in text
    assert "60000.5" in text and "maximum 60000" in text and "N" in text
    assert isinstance(info.value, HilError) and isinstance(info.value, ValueError)
    with pytest.raises(EncodeError, match=r"c_dq_rate.*-5\.1.*minimum -5"):
        PROTOCOL.encode_exchange(2, c_dq=0.0, c_dq_rate=-5.1, counter=0)
    with pytest.raises(EncodeError, match=r"alive_counter.*16.*maximum 15"):
        PROTOCOL.encode_exchange(2, c_dq=0.0, c_dq_rate=0.0, counter=16)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1.0", None])
def test_non_finite_or_non_numeric_values_raise(bad: object) -> None:
    with pytest.raises(EncodeError, match="force_n"):
        PROTOCOL.encode_unit_frame(
            1,
            force_n=bad,  # type: ignore[arg-type]
            controlword=0,
            mode=10,
            c_dq=0.0,
            c_dq_rate=0.0,
            counter=0,
        )


def test_numpy_scalars_encode_like_python_numbers() -> None:
    reference = PROTOCOL.encode_command(1, force_n=1234.0, controlword=15, mode=10, counter=3)
    for kind in (np.float64, np.float32, np.int64):
        force: Any = kind(1234)
        msg = PROTOCOL.encode_command(
            1, force_n=force, controlword=int(np.int64(15)), mode=10, counter=3
        )
        assert bytes(msg.data) == bytes(reference.data)
    nan: Any = np.float32("nan")
    with pytest.raises(EncodeError, match="not a number"):
        PROTOCOL.encode_command(1, force_n=nan, controlword=15, mode=10, counter=3)


def test_unknown_leg_message_or_signal_raise() -> None:
    with pytest.raises(EncodeError, match="leg 7"):
        PROTOCOL.encode_heartbeat(7, state=5)
    with pytest.raises(EncodeError, match="no message named 'NOPE'"):
        PROTOCOL.encode("NOPE", {})
    with pytest.raises(EncodeError, match=r"unknown signal\(s\) \['speed'\].*missing \['status'"):
        PROTOCOL.encode(
            "FEEDBACK_1", {"alive_counter": 0, "speed": 1, "position_m": 3.0, "velocity_m_s": 0}
        )
    with pytest.raises(EncodeError, match="cycle -1"):
        PROTOCOL.encode_sync(-1)


# --- decoder rejections ---------------------------------------------------------------------------
def feedback(leg: int = 1, counter: int = 0, fd: bool = False) -> can.Message:
    return PROTOCOL.encode_feedback(
        leg, position_m=3.2, velocity_m_s=0.1, status=0x27, counter=counter, fd=fd
    )


def copy(msg: can.Message, **changes: object) -> can.Message:
    fields = {
        "arbitration_id": msg.arbitration_id,
        "data": bytearray(msg.data),
        "is_extended_id": msg.is_extended_id,
        "is_fd": msg.is_fd,
        "bitrate_switch": msg.bitrate_switch,
    }
    fields.update(changes)
    return can.Message(**fields)  # type: ignore[arg-type]


def rejected(decoder: Decoder, msg: can.Message, reason: Reason) -> Rejected:
    before = decoder.rejections[reason]
    result = decoder.decode(msg)
    assert isinstance(result, Rejected), f"accepted: {result}"
    assert not result.ok
    assert result.reason is reason, str(result)
    assert decoder.rejections[reason] == before + 1
    assert f"0x{msg.arbitration_id:03X}" in str(result)
    assert reason.value in str(result)
    return result


def test_wrong_crc_is_rejected_and_counted() -> None:
    decoder = PROTOCOL.decoder()
    msg = feedback()
    msg.data[4] ^= 0x01
    result = rejected(decoder, msg, Reason.BAD_CRC)
    assert "FEEDBACK_1" in str(result) and "data id 0x1181" in str(result)
    # the CRC byte itself corrupted
    msg = feedback()
    msg.data[0] ^= 0xFF
    rejected(decoder, msg, Reason.BAD_CRC)
    assert decoder.accepted == 0


def test_frame_copied_to_another_id_fails_the_crc() -> None:
    decoder = PROTOCOL.decoder()
    rejected(decoder, copy(feedback(leg=1), arbitration_id=0x182), Reason.BAD_CRC)
    # the same content sent as the FD twin of the message
    twin = copy(feedback(leg=1), arbitration_id=0x281, is_fd=True, bitrate_switch=True)
    rejected(decoder, twin, Reason.BAD_CRC)
    command = PROTOCOL.encode_command(1, force_n=100.0, controlword=0x0F, mode=10, counter=0)
    payload = bytearray(command.data)
    rejected(decoder, copy(command, arbitration_id=0x202, data=payload), Reason.BAD_CRC)


def test_stale_and_replayed_frames_are_rejected() -> None:
    decoder = PROTOCOL.decoder()
    frames = [feedback(counter=c) for c in range(5)]
    for frame in frames[:4]:
        assert isinstance(decoder.decode(frame), Decoded)
    result = rejected(decoder, frames[3], Reason.STALE)  # exact repeat
    assert "alive counter 3 after 3" in str(result)
    rejected(decoder, frames[1], Reason.STALE)  # an older frame replayed
    assert isinstance(decoder.decode(frames[4]), Decoded)  # the stream goes on
    assert decoder.rejections[Reason.STALE] == 2


def test_small_counter_jump_is_accepted_and_counted_as_lost_frames() -> None:
    decoder = PROTOCOL.decoder()
    assert isinstance(decoder.decode(feedback(counter=14)), Decoded)
    result = decoder.decode(feedback(counter=1))  # 15 and 0 lost
    assert isinstance(result, Decoded)
    assert result.lost == 2
    assert (decoder.jumps_accepted, decoder.lost_frames) == (1, 2)


def test_large_counter_jump_is_rejected_then_resynchronised() -> None:
    decoder = PROTOCOL.decoder()
    assert isinstance(decoder.decode(feedback(counter=0)), Decoded)
    result = rejected(decoder, feedback(counter=6), Reason.COUNTER_JUMP)
    assert "5 frames lost" in str(result)
    assert isinstance(decoder.decode(feedback(counter=7)), Decoded)


def test_counter_state_is_per_identifier_and_reset() -> None:
    decoder = PROTOCOL.decoder()
    assert isinstance(decoder.decode(feedback(leg=1, counter=3)), Decoded)
    assert isinstance(decoder.decode(feedback(leg=2, counter=3)), Decoded)
    rejected(decoder, feedback(leg=1, counter=3), Reason.STALE)
    decoder.reset(0x181)
    assert isinstance(decoder.decode(feedback(leg=1, counter=3)), Decoded)
    decoder.reset()
    assert isinstance(decoder.decode(feedback(leg=2, counter=3)), Decoded)


def test_wrong_length_is_rejected() -> None:
    decoder = PROTOCOL.decoder()
    msg = feedback()
    result = rejected(decoder, copy(msg, data=msg.data[:7]), Reason.WRONG_LENGTH)
    assert "7 bytes, the DBC says 8" in str(result)
    rejected(decoder, copy(msg, data=msg.data + b"\x00"), Reason.WRONG_LENGTH)
    remote = can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False)
    rejected(decoder, remote, Reason.WRONG_LENGTH)


def test_frame_format_must_match_the_dbc() -> None:
    decoder = PROTOCOL.decoder()
    fd_msg = feedback(fd=True)
    result = rejected(decoder, copy(fd_msg, is_fd=False, bitrate_switch=False), Reason.WRONG_FORMAT)
    assert "classical CAN frame, the DBC says CAN FD" in str(result)
    rejected(decoder, copy(feedback(), is_fd=True), Reason.WRONG_FORMAT)
    # the bit-rate switch as the DBC's CANFD_BRS (the FD profiles' data phase; the bus load is
    # budgeted with it): an FD frame without it, or a classical frame claiming it, is refused
    assert PROTOCOL.message("FEEDBACK_FD_1").bitrate_switch
    result = rejected(decoder, copy(fd_msg, bitrate_switch=False), Reason.WRONG_FORMAT)
    assert "bit-rate switch off, the DBC says CANFD_BRS 1" in str(result)
    result = rejected(decoder, copy(feedback(), bitrate_switch=True), Reason.WRONG_FORMAT)
    assert "bit-rate switch on, the DBC says a classical frame" in str(result)
    assert decoder.rejections[Reason.WRONG_FORMAT] == 4 and decoder.accepted == 0
    # the same frames with the DBC's flags pass (nothing else was wrong with them)
    assert isinstance(decoder.decode(fd_msg), Decoded)
    assert isinstance(decoder.decode(feedback()), Decoded)


def test_dlc_must_give_the_data_length() -> None:
    """python-can's ``dlc`` is the payload length in bytes: a frame whose DLC says otherwise
    (a log or a driver that disagrees with itself) is refused as a wrong length."""
    decoder = PROTOCOL.decoder()
    for fd, dlc in ((False, 7), (False, 0), (False, 15), (True, 12), (True, 7)):
        msg = feedback(fd=fd)
        result = rejected(decoder, copy(msg, dlc=dlc), Reason.WRONG_LENGTH)
        assert f"DLC {dlc} with 8 data bytes" in str(result)
    assert decoder.accepted == 0
    assert isinstance(decoder.decode(copy(feedback(), dlc=8)), Decoded)


def test_unknown_identifier_extended_id_and_error_frame_are_rejected() -> None:
    decoder = PROTOCOL.decoder()
    result = rejected(decoder, copy(feedback(), arbitration_id=0x190), Reason.UNKNOWN_ID)
    assert "0x190" in str(result)
    rejected(decoder, copy(feedback(), is_extended_id=True), Reason.UNKNOWN_ID)
    error = can.Message(arbitration_id=0x181, is_error_frame=True, is_extended_id=False)
    rejected(decoder, error, Reason.UNKNOWN_ID)
    assert decoder.rejections[Reason.UNKNOWN_ID] == 3


def test_out_of_range_values_are_rejected() -> None:
    decoder = PROTOCOL.decoder()
    layout = PROTOCOL.message("FEEDBACK_1")
    position = layout.signal("position_m")
    # a well-formed frame (valid CRC and counter) with a raw position above 6.0 m
    raw_values = {
        "alive_counter": 0,
        "status": 0x27,
        "position_m": 0,
        "velocity_m_s": 0,
    }
    acc = 0
    for name, raw in raw_values.items():
        sig = layout.signal(name)
        acc |= (raw & sig.mask) << sig.start
    acc |= (position.raw_max + 1) << position.start
    data = bytearray(acc.to_bytes(8, "little"))
    data[0] = e2e_crc(layout.data_id or 0, data)
    msg = can.Message(arbitration_id=0x181, data=data, is_extended_id=False)
    result = rejected(decoder, msg, Reason.OUT_OF_RANGE)
    assert "position_m" in str(result) and "6.000001" in str(result) and "[2, 6]" in str(result)
    heartbeat = can.Message(arbitration_id=0x701, data=b"\x85", is_extended_id=False)
    rejected(decoder, heartbeat, Reason.OUT_OF_RANGE)  # toggle bit set


def test_rejections_are_never_returned_as_data() -> None:
    decoder = PROTOCOL.decoder()
    result = decoder.decode(copy(feedback(), arbitration_id=0x182))
    assert isinstance(result, Rejected)
    assert not hasattr(result, "values")


@settings(max_examples=300)
@given(
    frame_id=st.sampled_from([m.frame_id for m in MESSAGES] + [0x000, 0x7FF]),
    data=st.binary(max_size=64),
    is_fd=st.booleans(),
    is_extended_id=st.booleans(),
)
def test_decode_never_raises(frame_id: int, data: bytes, is_fd: bool, is_extended_id: bool) -> None:
    decoder = PROTOCOL.decoder()
    msg = can.Message(
        arbitration_id=frame_id, data=data, is_fd=is_fd, is_extended_id=is_extended_id
    )
    for _ in range(2):
        result = decoder.decode(msg)
        assert isinstance(result, Decoded | Rejected)
    assert decoder.accepted + sum(decoder.rejections.values()) == 2
