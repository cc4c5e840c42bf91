"""Codec benchmark: per-frame encode and decode time, against cantools, and per control cycle.

Run: ``python -m benchmarks.codec_bench``. Prints figures, asserts nothing. The control-cycle
figure is the codec work of a controller node running all six leg units for one cycle:

* classical: decode 6 FEEDBACK, encode 6 EXCHANGE, decode 12 EXCHANGE (each unit reads both
  neighbours), encode 6 COMMAND, encode 1 SYNC;
* FD: decode 6 FEEDBACK_FD, encode 6 UNIT, decode 12 UNIT, encode 1 SYNC_FD.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

import can

from hil.protocol.codec import Decoder, Protocol

REPEATS = 7
LEGS = range(1, 7)


def _per_call_us(fn: Callable[[], object], number: int) -> float:
    """Median over REPEATS runs of the mean time per call, microseconds."""
    runs = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - t0) / number * 1e6)
    return statistics.median(runs)


def _feedback(p: Protocol, leg: int, counter: int, fd: bool) -> can.Message:
    return p.encode_feedback(
        leg, position_m=3.4 + 0.01 * leg, velocity_m_s=0.2, status=0x27, counter=counter, fd=fd
    )


def per_frame(p: Protocol) -> None:
    print("per frame (fast path), us        encode   decode   cantools enc+dec")
    makers: dict[str, Callable[[int], can.Message]] = {
        "FEEDBACK_1": lambda c: _feedback(p, 1, c, False),
        "EXCHANGE_1": lambda c: p.encode_exchange(1, c_dq=1e-3, c_dq_rate=-0.01, counter=c),
        "COMMAND_1": lambda c: p.encode_command(
            1, force_n=4079.0, controlword=0x0F, mode=10, counter=c
        ),
        "FEEDBACK_FD_1": lambda c: _feedback(p, 1, c, True),
        "UNIT_1": lambda c: p.encode_unit_frame(
            1, force_n=4079.0, controlword=0x0F, mode=10, c_dq=1e-3, c_dq_rate=-0.01, counter=c
        ),
        "SYNC": lambda c: p.encode_sync(c),
    }
    number = 20_000
    for name, make in makers.items():
        counter = iter(range(10**9))

        def encode(make: Callable[[int], can.Message] = make, i: Iterator[int] = counter) -> object:
            return make(next(i) % 16)

        encode_us = _per_call_us(encode, number)
        frames = [make(c % 16) for c in range(number)]
        decoder = Decoder(p)
        index = iter(range(10**9))

        def decode(
            frames: list[can.Message] = frames, d: Decoder = decoder, i: Iterator[int] = index
        ) -> object:
            return d.decode(frames[next(i) % number])

        decode_us = _per_call_us(decode, number)
        reference = p.database.get_message_by_name(name)
        data = bytes(frames[0].data)
        values = reference.decode(data, decode_choices=False)

        def cantools_roundtrip(m: Any = reference, v: Any = values, d: bytes = data) -> object:
            m.encode(v)
            return m.decode(d, decode_choices=False)

        cantools_us = _per_call_us(cantools_roundtrip, number // 4)
        print(f"  {name:<16} {encode_us:>20.2f} {decode_us:>8.2f} {cantools_us:>18.2f}")


def control_cycle(p: Protocol, fd: bool) -> float:
    """Codec time of one control cycle of a controller running all six leg units, us."""
    neighbours = {leg: ((leg - 2) % 6 + 1, leg % 6 + 1) for leg in LEGS}
    decoder = Decoder(p)
    cycle = [0]

    def one_cycle() -> None:
        k = cycle[0]
        cycle[0] = k + 1
        c = k % 16
        p.encode_sync(k, fd=fd)
        feedback = [_feedback(p, leg, c, fd) for leg in LEGS]  # the drives' work, not timed
        t0 = time.perf_counter()
        for msg in feedback:
            decoder.decode(msg)
        if fd:
            out = {
                leg: p.encode_unit_frame(
                    leg,
                    force_n=4000.0,
                    controlword=0x0F,
                    mode=10,
                    c_dq=1e-4,
                    c_dq_rate=0.0,
                    counter=c,
                )
                for leg in LEGS
            }
        else:
            out = {leg: p.encode_exchange(leg, c_dq=1e-4, c_dq_rate=0.0, counter=c) for leg in LEGS}
        for leg in LEGS:
            for nb in neighbours[leg]:
                unit_decoders[leg].decode(out[nb])
        if not fd:
            for leg in LEGS:
                p.encode_command(leg, force_n=4000.0, controlword=0x0F, mode=10, counter=c)
        times.append((time.perf_counter() - t0) * 1e6)

    unit_decoders = {leg: Decoder(p) for leg in LEGS}  # each unit checks its neighbours' frames
    times: list[float] = []
    for _ in range(5000):
        one_cycle()
    sync_us = _per_call_us(lambda: p.encode_sync(1, fd=fd), 5000)
    return statistics.median(times) + sync_us


def main() -> None:
    p = Protocol.load()
    per_frame(p)
    print("control cycle, codec work of 6 leg units (median), us")
    classical = control_cycle(p, False)
    print(f"  classical (6 FB dec, 6 EX enc, 12 EX dec, 6 CMD enc, SYNC): {classical:.1f}")
    fd = control_cycle(p, True)
    print(f"  FD        (6 FB dec, 6 UNIT enc, 12 UNIT dec, SYNC):        {fd:.1f}")


if __name__ == "__main__":
    main()
