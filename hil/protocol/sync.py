"""The SYNC's cycle counter (CiA 301 synchronous counter) and its unwrapping.

The SYNC (and SYNC_FD) carries a one-byte ``cycle_counter`` running 1..240, as CiA 301's
synchronous counter with overflow value 240 (object 0x1019): the SYNC of control cycle ``k``
(``k = 0, 1, ...``, the unwrapped cycle number every node works with) carries
``k mod 240 + 1``. Its alive counter is ``k mod 16`` and 240 is a multiple of 16, so the whole
frame (counter, alive counter, CRC) repeats with period 240: there are exactly 240 distinct SYNC
frames, :func:`sync_sequence`, which the kernel's broadcast manager can cycle through
(:mod:`hil.bus.kernel_sync`; it holds at most 256 frames).

Every receiver reconstructs the unwrapped cycle by counting wraps (:class:`CycleUnwrapper`, or
:func:`unwrap` against the receiver's own idea of the cycle): a counter up to half the overflow
(120) ahead of the last one is a later SYNC (the ones in between were lost), anything else is a
repeat or an older SYNC (stale). The first SYNC a receiver sees is taken to be in the first
turn of the counter (cycle = counter - 1): every node must hear the run's first SYNC, which the
NMT start-up handshake ensures (the master sends SYNC 0 only after every node has answered).

This module is the only place that does this arithmetic. The overflow is checked against the
DBC's ``cycle_counter`` range when a sequence is built (:func:`check_counter_signal`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from hil.errors import ProtocolError
from hil.protocol.names import SYNC, SYNC_FD

if TYPE_CHECKING:
    import can

    from hil.protocol.codec import Protocol

SYNC_COUNTER_OVERFLOW = 240
"""CiA 301 object 0x1019 (synchronous counter overflow value): the counter runs 1..240."""

MAX_FORWARD = SYNC_COUNTER_OVERFLOW // 2
"""A counter at most this far ahead of the last one is a later SYNC (120: 119 SYNCs lost)."""

CYCLE_COUNTER_SIGNAL = "cycle_counter"
"""The SYNC's counter signal in the DBC."""


def sync_counter(cycle: int) -> int:
    """The SYNC counter of unwrapped control cycle ``cycle`` >= 0: ``cycle mod 240 + 1``."""
    if isinstance(cycle, bool) or not isinstance(cycle, int) or cycle < 0:
        raise ValueError(f"SYNC cycle {cycle!r} must be an int >= 0")
    return cycle % SYNC_COUNTER_OVERFLOW + 1


def _check_counter(counter: int) -> None:
    if isinstance(counter, bool) or not isinstance(counter, int):
        raise ValueError(f"SYNC counter {counter!r} must be an int")
    if not 1 <= counter <= SYNC_COUNTER_OVERFLOW:
        raise ValueError(f"SYNC counter {counter} is outside 1..{SYNC_COUNTER_OVERFLOW}")


def first_cycle(counter: int) -> int:
    """The cycle of the first SYNC a receiver hears: the counter's first turn, counter - 1."""
    _check_counter(counter)
    return counter - 1


def unwrap(counter: int, last_cycle: int) -> int:
    """The unwrapped cycle of a SYNC with ``counter`` received after the SYNC of ``last_cycle``.

    ``last_cycle + 1 .. last_cycle + 120`` if the counter is 1..120 ahead (a later SYNC; the
    ones in between were lost), else ``last_cycle - 119 .. last_cycle`` (a repeat or an older
    SYNC). For the first SYNC heard use :func:`first_cycle`.
    """
    _check_counter(counter)
    step = (counter - 1 - last_cycle) % SYNC_COUNTER_OVERFLOW
    return last_cycle + step if step <= MAX_FORWARD else last_cycle + step - SYNC_COUNTER_OVERFLOW


@dataclass(frozen=True, slots=True)
class SyncCycle:
    """What one received SYNC counter means: its unwrapped ``cycle``; ``lost`` SYNCs missing
    just before it (0 in sequence); ``stale`` for a repeat or an older SYNC (not a new cycle:
    ``cycle`` is then the past cycle it belongs to, and the unwrapper did not move)."""

    cycle: int
    lost: int = 0
    stale: bool = False


class CycleUnwrapper:
    """Unwrapped cycle numbers from successive SYNC counters (1..240), by counting wraps.

    The first counter is taken to be in the counter's first turn (cycle = counter - 1). Counts:
    ``lost`` (SYNCs missing between new ones), ``stale`` (repeats and older SYNCs).
    """

    __slots__ = ("last", "lost", "stale")

    def __init__(self) -> None:
        self.last: int | None = None  # the cycle of the last new SYNC
        self.lost = 0
        self.stale = 0

    def update(self, counter: int) -> SyncCycle:
        """Account for one received SYNC counter (1..240; ValueError otherwise)."""
        last = self.last
        if last is None:
            self.last = cycle = first_cycle(counter)
            return SyncCycle(cycle)
        cycle = unwrap(counter, last)
        if cycle <= last:
            self.stale += 1
            return SyncCycle(cycle, stale=True)
        lost = cycle - last - 1
        self.lost += lost
        self.last = cycle
        return SyncCycle(cycle, lost)


def check_counter_signal(protocol: Protocol) -> None:
    """The DBC's SYNC and SYNC_FD ``cycle_counter`` must run 1..SYNC_COUNTER_OVERFLOW."""
    for name in (SYNC, SYNC_FD):
        sig = protocol.message(name).signal(CYCLE_COUNTER_SIGNAL)
        if (sig.minimum, sig.maximum) != (1, SYNC_COUNTER_OVERFLOW):
            raise ProtocolError(
                f"DBC {protocol.source}: message {name} signal '{CYCLE_COUNTER_SIGNAL}' has "
                f"the range [{sig.minimum}, {sig.maximum}], the SYNC counter needs "
                f"[1, {SYNC_COUNTER_OVERFLOW}] (CiA 301 overflow value {SYNC_COUNTER_OVERFLOW})"
            )


def sync_sequence(protocol: Protocol, fd: bool) -> list[can.Message]:
    """The 240 distinct SYNC (``fd``: SYNC_FD) frames, ``protocol.encode_sync(k)`` for
    k = 0..239, byte for byte: the SYNC of cycle k is element ``k mod 240``."""
    check_counter_signal(protocol)
    return [protocol.encode_sync(k, fd=fd) for k in range(SYNC_COUNTER_OVERFLOW)]
