"""End-to-end protection: CRC-8 SAE J1850 with a 16-bit data id, and the 4-bit alive counter.

Scheme (AUTOSAR E2E profile 1 in spirit, not claimed bit-compatible with an AUTOSAR stack):

* CRC-8 SAE J1850: polynomial 0x1D, initial value 0xFF, final xor 0xFF, no reflection
  (check value of ``b"123456789"`` is 0x4B).
* The CRC runs over the message's 16-bit data id, **low byte first, then high byte**, followed
  by every payload byte except the CRC byte, in payload order. The data id is the DBC message
  attribute ``E2EDataId`` (0x1000 + identifier), so a frame copied to another identifier fails.
* The alive counter is 4 bits; the sender adds 1 (mod 16) per transmission of a message.

Receiver rule for the alive counter (``delta = (received - last) mod 16``):

====================  ==========================================================================
delta                 verdict
====================  ==========================================================================
1                     :attr:`CounterVerdict.OK`
2 .. 1 + MAX_LOST     :attr:`CounterVerdict.LOST` -- accepted; ``delta - 1`` frames were lost
MAX_LOST + 2 .. 8     :attr:`CounterVerdict.JUMP` -- rejected; the receiver resynchronises on it
0, 9 .. 15            :attr:`CounterVerdict.STALE` -- rejected (a repeat, or one of the 7 values
                      behind the last one: a replayed or delayed old frame); state unchanged
====================  ==========================================================================

A sender that restarts with an arbitrary counter is accepted again after at most 8 rejected
frames without any reset; :meth:`hil.protocol.codec.Decoder.reset` shortens that (e.g. on a
heartbeat boot-up).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
COUNTER_MODULO = 16
MAX_LOST = 2
"""Frames that may be lost between two accepted frames (delta up to 1 + MAX_LOST accepted)."""
STALE_WINDOW = 7
"""Counter values behind the last one (deltas 9..15) judged stale, like a repeat (delta 0)."""


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _make_table()


def crc8_update(crc: int, data: Iterable[int]) -> int:
    """Feed bytes into a running (not yet final-xored) CRC-8 SAE J1850 register."""
    table = CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc8_sae_j1850(data: Iterable[int]) -> int:
    """CRC-8 SAE J1850 of ``data`` (init 0xFF, final xor 0xFF)."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOROUT


def data_id_seed(data_id: int) -> int:
    """CRC register after the data id (low byte, then high byte): the start of every frame CRC."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data id {data_id!r} is outside 0..0xFFFF")
    return crc8_update(CRC8_INIT, (data_id & 0xFF, data_id >> 8))


def e2e_crc(data_id: int, payload: bytes | bytearray, crc_index: int = 0) -> int:
    """CRC of a frame: data id (low, high) then every payload byte except ``payload[crc_index]``.

    The byte at ``crc_index`` is skipped whatever it holds, so the same call computes the CRC to
    send and the CRC to compare with on receipt.
    """
    crc = data_id_seed(data_id)
    crc = crc8_update(crc, payload[:crc_index])
    crc = crc8_update(crc, payload[crc_index + 1 :])
    return crc ^ CRC8_XOROUT


class CounterVerdict(enum.Enum):
    """Outcome of checking a received alive counter against the last accepted one."""

    FIRST = "first"
    OK = "ok"
    LOST = "lost"
    JUMP = "jump"
    STALE = "stale"


def check_counter(last: int | None, received: int) -> tuple[CounterVerdict, int]:
    """Judge ``received`` against ``last`` (``None``: nothing received yet).

    Returns the verdict and ``delta`` (``(received - last) mod 16``, 0 for :attr:`FIRST`).
    Pure: the caller updates its state -- to ``received`` for FIRST, OK, LOST and JUMP, not for
    STALE.
    """
    if last is None:
        return CounterVerdict.FIRST, 0
    delta = (received - last) % COUNTER_MODULO
    if delta == 1:
        return CounterVerdict.OK, delta
    if 2 <= delta <= 1 + MAX_LOST:
        return CounterVerdict.LOST, delta
    if delta == 0 or delta >= COUNTER_MODULO - STALE_WINDOW:
        return CounterVerdict.STALE, delta
    return CounterVerdict.JUMP, delta


class AliveCounter:
    """Sender side of one message's alive counter: 0, 1, ..., 15, 0, ...

    >>> c = AliveCounter()
    >>> [c.next() for _ in range(3)]
    [0, 1, 2]
    """

    __slots__ = ("_value",)

    def __init__(self, start: int = 0) -> None:
        if not 0 <= start < COUNTER_MODULO:
            raise ValueError(f"alive counter start {start!r} is outside 0..{COUNTER_MODULO - 1}")
        self._value = start

    @property
    def value(self) -> int:
        """The value the next call to :meth:`next` returns."""
        return self._value

    def next(self) -> int:
        """Return the counter for this transmission and advance by one (mod 16)."""
        value = self._value
        self._value = (value + 1) % COUNTER_MODULO
        return value

    def __repr__(self) -> str:
        return f"AliveCounter(next={self._value})"
