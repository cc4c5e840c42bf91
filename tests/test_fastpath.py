"""The compiled hot-path functions against the checking decoder and the generic packer."""

from __future__ import annotations

import random

import can
import pytest

from hil.errors import EncodeError
from hil.protocol.codec import COMMAND, UNIT, Decoded, Protocol
from hil.protocol.layout import COUNTER_SIGNAL, MessageLayout, frame_crc, pack

PROTOCOL = Protocol.load()
E2E = [layout for layout in PROTOCOL.messages if layout.is_e2e]


def _values(layout: MessageLayout, rng: random.Random) -> dict[str, float]:
    """In-range values of every signal but the CRC: the limits, -0.0 or uniform."""
    values: dict[str, float] = {}
    for sig in layout.signals:
        if sig.name == "crc":
            continue
        if sig.scale == 1 and sig.offset == 0:
            values[sig.name] = rng.randint(int(sig.minimum), int(sig.maximum))
        else:
            value = rng.choice([-0.0, sig.minimum, sig.maximum, None])
            if value is None or not sig.minimum <= value <= sig.maximum:
                value = rng.uniform(sig.minimum, sig.maximum)
            values[sig.name] = value
    return values


def _frame(layout: MessageLayout, rng: random.Random) -> can.Message:
    """A frame on ``layout``'s identifier: a good one half the time, else random bytes (the
    CRC right half of the time); now and then a bit flipped, another length, DLC, format or
    bit-rate switch, an extended id, an error or a remote frame."""
    if rng.random() < 0.5:
        data = pack(layout, _values(layout, rng))
        if rng.random() < 0.1:
            data[rng.randrange(layout.length)] ^= 1 << rng.randrange(8)
    else:
        data = bytearray(rng.getrandbits(8) for _ in range(layout.length))
        if rng.random() < 0.5:
            data[layout.crc_index or 0] = frame_crc(layout, data)
    if rng.random() < 0.05:
        data = data[: rng.randrange(len(data))]
    return can.Message(
        arbitration_id=layout.frame_id,
        data=data,
        dlc=len(data) if rng.random() < 0.95 else rng.choice([len(data) - 1, len(data) + 1]),
        is_extended_id=rng.random() < 0.02,
        is_fd=layout.is_fd if rng.random() < 0.95 else not layout.is_fd,
        bitrate_switch=layout.bitrate_switch if rng.random() < 0.95 else not layout.bitrate_switch,
        is_error_frame=rng.random() < 0.01,
        is_remote_frame=rng.random() < 0.01,
    )


@pytest.mark.parametrize("layout", E2E, ids=lambda layout: layout.name)
def test_receiver_agrees_with_decode_and_leaves_every_other_frame_to_it(
    layout: MessageLayout,
) -> None:
    rng = random.Random(layout.frame_id)
    order = (COUNTER_SIGNAL, *reversed([n for n in layout.signal_names if n != COUNTER_SIGNAL]))
    fast, full = PROTOCOL.decoder(), PROTOCOL.decoder()
    receive = fast.receiver(layout.name, order)
    used = 0
    for _ in range(3000):
        msg = _frame(layout, rng)
        counter = (int.from_bytes(msg.data, "little") >> layout.signal(COUNTER_SIGNAL).start) & 15
        last = rng.choice([None, (counter - 1) % 16, (counter - 1) % 16, rng.randrange(16)])
        for d in (fast, full):
            d.reset()
            if last is not None:
                d._last[layout.frame_id] = last
        accepted = fast.accepted
        values = receive(msg)
        result = full.decode(msg)
        if values is None:  # nothing changed; decode() gives the verdict
            assert fast._last.get(layout.frame_id) == last and fast.accepted == accepted
            assert not (
                isinstance(result, Decoded)
                and last is not None
                and result.counter is not None
                and (result.counter - last) % 16 == 1
            )
            continue
        used += 1
        assert isinstance(result, Decoded) and result.lost == 0
        assert [repr(v) for v in values] == [repr(result.values[n]) for n in order]
        assert fast._last == full._last and fast.accepted == accepted + 1
    assert used > 50  # the good case was exercised


@pytest.mark.parametrize("leg", [1, 4, 6])
def test_framer_with_fixed_fields_gives_the_typed_encoders_frames(leg: int) -> None:
    rng = random.Random(leg)
    unit = PROTOCOL.framer(UNIT, leg, mode=10, controlword=0x0F)
    command = PROTOCOL.framer(COMMAND, leg, mode=10, controlword=0x0F)
    for _ in range(2000):
        counter = rng.randrange(16)
        force = rng.choice([-0.0, 0.0, 60000.0, -60000.0, rng.uniform(-6e4, 6e4)])
        c_dq, rate = rng.choice([-0.0, 0.5, rng.uniform(-0.5, 0.5)]), rng.uniform(-5, 5)
        a = unit(counter, force, c_dq, rate)
        b = PROTOCOL.encode_unit_frame(
            leg, force_n=force, controlword=15, mode=10, c_dq=c_dq, c_dq_rate=rate, counter=counter
        )
        assert bytes(a.data) == bytes(b.data)
        assert (a.arbitration_id, a.is_fd, a.bitrate_switch, a.is_extended_id) == (
            b.arbitration_id,
            b.is_fd,
            b.bitrate_switch,
            b.is_extended_id,
        )
        a = command(counter, force)
        b = PROTOCOL.encode_command(leg, force_n=force, controlword=0x0F, mode=10, counter=counter)
        assert bytes(a.data) == bytes(b.data) and a.arbitration_id == b.arbitration_id
    with pytest.raises(EncodeError, match="force_n"):
        unit(0, 60000.5, 0.0, 0.0)
    with pytest.raises(EncodeError, match="'mode' value 11"):
        PROTOCOL.framer(UNIT, leg, mode=11)


def test_packers_equal_the_generic_pack_at_the_limits_and_at_minus_zero() -> None:
    rng = random.Random(5)
    for layout in PROTOCOL.messages:
        packer = PROTOCOL.codec(layout.name).packer
        for _ in range(200):
            values = _values(layout, rng)
            assert packer(*(values[n] for n in layout.signal_names)) == pack(layout, values)
