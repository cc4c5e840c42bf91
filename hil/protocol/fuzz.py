"""Seeded fuzz corpus of CAN frames for the receiving side (:class:`~hil.protocol.codec.Decoder`).

:func:`random_frames` yields ``n`` frames, each labelled with its :class:`Category`:

* **uniform** frames: a random 11-bit (``uniform_standard``) or 29-bit (``uniform_extended``)
  identifier, classical or CAN FD at random (bit-rate switch on or off), a random length
  (classical 0..8, FD one of the DLC sizes 0..8, 12, 16, 20, 24, 32, 48, 64) and payload;
  ``aimed_id``: the same but on one of the DBC's identifiers; ``error_frame``;
  ``remote_frame`` (random identifier, random DLC, no data);
* **near misses** on the E2E-protected messages: ``near_random_payload`` (a DBC identifier with
  the right length and format, a random payload), ``near_bit_flip`` (a genuine frame with one
  payload bit flipped), ``near_copied_id`` (a genuine frame sent on another DBC identifier of
  the same length, in that identifier's format), ``near_replay`` (a genuine frame sent
  earlier, replayed with its old alive counter: a repeat or one of the
  :data:`~hil.protocol.e2e.STALE_WINDOW` values behind the last one sent);
* ``genuine`` frames: every DBC message with in-range values and, for E2E messages, a
  consecutive alive counter per identifier, as the real sender would send them. The corpus
  starts with one genuine frame of every message, so a receiver has counter state for every
  identifier before the first forged frame.

The derived near misses (bit flip, copy) do not advance the sender's alive counter: the
genuine stream stays consecutive, as if the corrupted copy had been injected by a third party.

What E2E can and cannot do against this corpus: the CRC-8 detects every single-bit error and
every copy onto another identifier of the DBC (the data ids differ); a replay inside the stale
window is rejected by the alive counter. A *random* payload on a right identifier, length and
format passes the CRC with probability 1/256 and the counter check with probability 3/16
(deltas 1, 2, 3 accepted, :mod:`hil.protocol.e2e`), then must still have every signal within
its DBC range: that residual rate is the limit of an 8-bit CRC with a 4-bit counter, not a
defect. Messages without E2E (NMT, the heartbeats: CANopen protects neither) accept any
in-range payload.

``python -m hil.protocol.fuzz --n 100000 --seed 0`` prints, per category, how many frames a fresh
decoder accepted and why it rejected the others.
"""

from __future__ import annotations

import argparse
import enum
import random
import sys
from collections import Counter, deque
from collections.abc import Iterator, Mapping, Sequence
from typing import NamedTuple

import can

from hil.protocol.codec import Decoded, Protocol
from hil.protocol.e2e import STALE_WINDOW, AliveCounter
from hil.protocol.layout import COUNTER_SIGNAL, MessageLayout, Number

CLASSICAL_SIZES = tuple(range(9))
FD_SIZES = (*range(9), 12, 16, 20, 24, 32, 48, 64)


class Category(enum.Enum):
    """What kind of frame a fuzzed frame is."""

    GENUINE = "genuine"
    UNIFORM_STANDARD = "uniform_standard"
    UNIFORM_EXTENDED = "uniform_extended"
    AIMED_ID = "aimed_id"
    ERROR_FRAME = "error_frame"
    REMOTE_FRAME = "remote_frame"
    NEAR_RANDOM_PAYLOAD = "near_random_payload"
    NEAR_BIT_FLIP = "near_bit_flip"
    NEAR_COPIED_ID = "near_copied_id"
    NEAR_REPLAY = "near_replay"

    @property
    def near_miss(self) -> bool:
        return self.value.startswith("near_")


DEFAULT_WEIGHTS: Mapping[Category, float] = {
    Category.GENUINE: 0.10,
    Category.UNIFORM_STANDARD: 0.20,
    Category.UNIFORM_EXTENDED: 0.08,
    Category.AIMED_ID: 0.10,
    Category.ERROR_FRAME: 0.02,
    Category.REMOTE_FRAME: 0.05,
    Category.NEAR_RANDOM_PAYLOAD: 0.30,
    Category.NEAR_BIT_FLIP: 0.05,
    Category.NEAR_COPIED_ID: 0.05,
    Category.NEAR_REPLAY: 0.05,
}
"""Share of each category after the warm-up (one genuine frame of every message)."""


class Fuzzed(NamedTuple):
    """One frame of the corpus and what it is."""

    msg: can.Message
    category: Category


class _Sender:
    """Genuine frames of one message: random in-range values, consecutive alive counter."""

    def __init__(self, protocol: Protocol, layout: MessageLayout, rng: random.Random) -> None:
        self.codec = protocol.codec(layout.name)
        self.layout = layout
        self.rng = rng
        self.counter = AliveCounter() if layout.is_e2e else None
        self.signals = [layout.signal(name) for name in layout.signal_names]
        self.sent: deque[tuple[int, bytes]] = deque(maxlen=STALE_WINDOW + 1)

    def frame(self, *, advance: bool) -> can.Message:
        values: list[Number] = []
        for sig in self.signals:
            if sig.name == COUNTER_SIGNAL and self.counter is not None:
                values.append(self.counter.next() if advance else self.counter.value)
                continue
            raw = self.rng.randint(sig.raw_min, sig.raw_max)
            value = raw if sig.scale == 1 and sig.offset == 0 else raw * sig.scale + sig.offset
            values.append(min(max(value, sig.minimum), sig.maximum))
        return self.codec.frame(*values)

    def genuine(self) -> can.Message:
        msg = self.frame(advance=True)
        if self.counter is not None:
            self.sent.append(((self.counter.value - 1) % 16, bytes(msg.data)))
        return msg


def _message(
    frame_id: int,
    data: bytes | bytearray,
    *,
    fd: bool,
    brs: bool = False,
    extended: bool = False,
) -> can.Message:
    return can.Message(
        arbitration_id=frame_id,
        data=data,
        is_extended_id=extended,
        is_fd=fd,
        bitrate_switch=fd and brs,
    )


class _Generator:
    def __init__(
        self, protocol: Protocol, rng: random.Random, weights: Mapping[Category, float]
    ) -> None:
        self.rng = rng
        self.layouts = protocol.messages
        self.e2e = [layout for layout in self.layouts if layout.is_e2e]
        if not self.e2e:
            raise ValueError("the DBC has no E2E-protected message to aim near misses at")
        self.senders = {layout.name: _Sender(protocol, layout, rng) for layout in self.layouts}
        self.peers = {
            layout.name: [
                other
                for other in self.e2e
                if other.length == layout.length and other.frame_id != layout.frame_id
            ]
            for layout in self.e2e
        }
        self.categories = list(weights)
        self.cum_weights = []
        total = 0.0
        for category in self.categories:
            total += weights[category]
            self.cum_weights.append(total)

    def random_shape(self, frame_id: int, *, extended: bool = False) -> can.Message:
        rng = self.rng
        fd = rng.random() < 0.5
        length = rng.choice(FD_SIZES if fd else CLASSICAL_SIZES)
        return _message(
            frame_id, rng.randbytes(length), fd=fd, brs=rng.random() < 0.5, extended=extended
        )

    def near(self, layout: MessageLayout, data: bytes | bytearray) -> can.Message:
        return _message(layout.frame_id, data, fd=layout.is_fd, brs=layout.bitrate_switch)

    def make(self, category: Category) -> can.Message:
        rng = self.rng
        if category is Category.GENUINE:
            return self.senders[rng.choice(self.layouts).name].genuine()
        if category is Category.UNIFORM_STANDARD:
            return self.random_shape(rng.getrandbits(11))
        if category is Category.UNIFORM_EXTENDED:
            return self.random_shape(rng.getrandbits(29), extended=True)
        if category is Category.AIMED_ID:
            return self.random_shape(rng.choice(self.layouts).frame_id)
        if category is Category.ERROR_FRAME:
            msg = _message(rng.getrandbits(11), rng.randbytes(rng.randint(0, 8)), fd=False)
            msg.is_error_frame = True
            return msg
        if category is Category.REMOTE_FRAME:
            extended = rng.random() < 0.3
            frame_id = (
                rng.getrandbits(29)
                if extended
                else rng.choice((rng.getrandbits(11), rng.choice(self.layouts).frame_id))
            )
            return can.Message(
                arbitration_id=frame_id,
                is_extended_id=extended,
                is_remote_frame=True,
                dlc=rng.randint(0, 8),
            )
        layout = rng.choice(self.e2e)
        if category is Category.NEAR_RANDOM_PAYLOAD:
            return self.near(layout, rng.randbytes(layout.length))
        if category is Category.NEAR_BIT_FLIP:
            data = self.senders[layout.name].frame(advance=False).data
            bit = rng.randrange(8 * layout.length)
            data[bit // 8] ^= 1 << (bit % 8)
            return self.near(layout, data)
        if category is Category.NEAR_COPIED_ID:
            target = rng.choice(self.peers[layout.name])
            return self.near(target, self.senders[layout.name].frame(advance=False).data)
        if category is Category.NEAR_REPLAY:
            sent = self.senders[layout.name].sent
            last = sent[-1][0]
            stale = [data for counter, data in sent if (counter - last) % 16 in _STALE_DELTAS]
            return self.near(layout, rng.choice(stale))
        raise ValueError(f"unknown category {category!r}")

    def draw(self) -> Category:
        return self.rng.choices(self.categories, cum_weights=self.cum_weights)[0]


_STALE_DELTAS = frozenset({0, *range(16 - STALE_WINDOW, 16)})


def random_frames(
    n: int,
    seed: int,
    *,
    protocol: Protocol,
    weights: Mapping[Category, float] | None = None,
) -> Iterator[Fuzzed]:
    """``n`` seeded random frames for ``protocol``'s receivers, each with its category.

    The same ``n``, ``seed``, DBC and ``weights`` (default :data:`DEFAULT_WEIGHTS`) give the
    same frames. The first frames are one genuine frame of every message (warm-up).
    """
    if n < 0:
        raise ValueError(f"n {n!r} must be >= 0")
    shares = dict(DEFAULT_WEIGHTS if weights is None else weights)
    if any(w < 0 for w in shares.values()) or sum(shares.values()) <= 0:
        raise ValueError(f"weights {shares!r} must be >= 0 with a positive sum")
    rng = random.Random(seed)
    gen = _Generator(protocol, rng, shares)
    count = 0
    for layout in gen.layouts:
        if count == n:
            return
        yield Fuzzed(gen.senders[layout.name].genuine(), Category.GENUINE)
        count += 1
    while count < n:
        category = gen.draw()
        yield Fuzzed(gen.make(category), category)
        count += 1


def tally(
    protocol: Protocol, frames: Sequence[Fuzzed] | Iterator[Fuzzed]
) -> dict[str, Counter[str]]:
    """Decode ``frames`` with a fresh decoder: per category, ``accepted`` and each reason."""
    decoder = protocol.decoder()
    table: dict[str, Counter[str]] = {}
    for fuzzed in frames:
        result = decoder.decode(fuzzed.msg)
        outcome = "accepted" if isinstance(result, Decoded) else result.reason.value
        table.setdefault(fuzzed.category.value, Counter())[outcome] += 1
    return table


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hil.protocol.fuzz", description="Fuzz a fresh decoder with a seeded corpus."
    )
    parser.add_argument("--n", type=int, default=100_000, help="frames (default 100000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--dbc", metavar="PATH", help="DBC file (default: the shipped one)")
    args = parser.parse_args(argv)
    protocol = Protocol.load(args.dbc)
    table = tally(protocol, random_frames(args.n, args.seed, protocol=protocol))
    for category in Category:
        outcomes = table.get(category.value, Counter())
        total = sum(outcomes.values())
        detail = ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()))
        print(f"{category.value:20s} {total:7d}  {detail}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
