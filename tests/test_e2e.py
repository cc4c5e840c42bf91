"""E2E protection: CRC-8 SAE J1850 check values, the data id fold, the alive counter rules."""

import pytest
from crccheck.crc import Crc8SaeJ1850  # installed with cantools; an independent implementation
from hypothesis import given
from hypothesis import strategies as st

from hil.protocol.e2e import (
    MAX_LOST,
    AliveCounter,
    CounterVerdict,
    check_counter,
    crc8_sae_j1850,
    data_id_seed,
    e2e_crc,
)


def crc8_bitwise(data: bytes, crc: int = 0xFF) -> int:
    """Textbook bit-by-bit CRC-8, poly 0x1D, MSB first, init 0xFF, final xor 0xFF."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_check_value_of_123456789_is_0x4b() -> None:
    # The catalogue check value of CRC-8/SAE-J1850 (init 0xFF, xorout 0xFF).
    assert crc8_sae_j1850(b"123456789") == 0x4B


@pytest.mark.parametrize(
    ("hex_data", "crc"),
    [  # AUTOSAR SWS CRC library test vectors for CRC8 SAE J1850
        ("00000000", 0x59),
        ("F20183", 0x37),
        ("0FAA0055", 0x79),
        ("00FF5511", 0xB8),
        ("332255AABBCCDDEEFF", 0xCB),
        ("926B55", 0x8C),
        ("FFFFFFFF", 0x74),
    ],
)
def test_autosar_check_values(hex_data: str, crc: int) -> None:
    assert crc8_sae_j1850(bytes.fromhex(hex_data)) == crc


@given(st.binary(max_size=64))
def test_table_crc_equals_bitwise_and_crccheck(data: bytes) -> None:
    assert crc8_sae_j1850(data) == crc8_bitwise(data) == Crc8SaeJ1850.calc(data)


def test_e2e_crc_folds_data_id_low_byte_first_and_skips_the_crc_byte() -> None:
    payload = bytes([0xAA, 0x01, 0x02, 0x03])  # byte 0 is the CRC slot: its content is ignored
    expected = crc8_bitwise(bytes([0x81, 0x11, 0x01, 0x02, 0x03]))  # data id 0x1181: 0x81, 0x11
    assert e2e_crc(0x1181, payload) == expected
    assert e2e_crc(0x1181, bytes([0x00]) + payload[1:]) == expected
    assert e2e_crc(0x1181, payload) != crc8_bitwise(bytes([0x11, 0x81, 0x01, 0x02, 0x03]))


def test_crc_index_other_than_zero() -> None:
    payload = bytes([0x01, 0x02, 0xEE, 0x03])
    assert e2e_crc(0x1234, payload, crc_index=2) == crc8_bitwise(bytes([0x34, 0x12, 1, 2, 3]))


@given(st.binary(min_size=2, max_size=16), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF))
def test_data_id_changes_the_crc(payload: bytes, id_a: int, id_b: int) -> None:
    # Two bytes of data id through an 8-bit CRC: distinct ids can collide (1 in 256), but
    # ids that differ in one byte never do (the CRC register map of a byte is a bijection).
    if id_a == id_b:
        return
    if (id_a & 0xFF) == (id_b & 0xFF) or (id_a >> 8) == (id_b >> 8):
        assert e2e_crc(id_a, payload) != e2e_crc(id_b, payload)


def test_adjacent_frame_ids_give_different_crcs() -> None:
    payload = bytes(8)
    crcs = {e2e_crc(0x1000 + frame_id, payload) for frame_id in range(0x180, 0x190)}
    assert len(crcs) == 16


def test_data_id_seed_rejects_out_of_range() -> None:
    with pytest.raises(ValueError, match=r"0x10000|65536"):
        data_id_seed(0x10000)


def test_alive_counter_wraps_mod_16() -> None:
    counter = AliveCounter(14)
    assert [counter.next() for _ in range(4)] == [14, 15, 0, 1]
    assert counter.value == 2
    with pytest.raises(ValueError, match="16"):
        AliveCounter(16)


@pytest.mark.parametrize(
    ("last", "received", "verdict", "delta"),
    [
        (None, 7, CounterVerdict.FIRST, 0),
        (3, 4, CounterVerdict.OK, 1),
        (15, 0, CounterVerdict.OK, 1),
        (3, 5, CounterVerdict.LOST, 2),
        (14, 1, CounterVerdict.LOST, 3),
        (3, 7, CounterVerdict.JUMP, 4),
        (3, 11, CounterVerdict.JUMP, 8),
        (3, 3, CounterVerdict.STALE, 0),
        (3, 2, CounterVerdict.STALE, 15),
        (3, 12, CounterVerdict.STALE, 9),
        (0, 15, CounterVerdict.STALE, 15),
    ],
)
def test_counter_rules(
    last: int | None, received: int, verdict: CounterVerdict, delta: int
) -> None:
    assert check_counter(last, received) == (verdict, delta)


def test_every_delta_has_exactly_one_verdict() -> None:
    verdicts = [check_counter(0, d)[0] for d in range(16)]
    assert verdicts.count(CounterVerdict.OK) == 1
    assert verdicts.count(CounterVerdict.LOST) == MAX_LOST
    assert verdicts[0] is CounterVerdict.STALE
    # every value behind the last one by 1..7 is stale: a replay is never accepted
    assert all(verdicts[16 - back] is CounterVerdict.STALE for back in range(1, 8))
