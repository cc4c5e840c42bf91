"""Worst-case bus load of a profile: bits per frame, bus time per control cycle, highest rate.

Formulas (worst-case bit stuffing, 3-bit interframe space included), as in can-utils'
``canframelen`` and ``canbusload``:

* Classical CAN (CFL_WORSTCASE, Davis et al. 2007): the stuffable part is ``g = 34 + 8 n`` bits
  (11-bit id; ``54 + 8 n`` for a 29-bit id), it gains at most ``(g - 1) // 4`` stuff bits, and
  13 bits are not stuffed (CRC delimiter, ACK slot and delimiter, 7 EOF, 3 IFS):
  ``55 + 10 n`` bits (11-bit id), ``80 + 10 n`` (29-bit).
* CAN FD with bit rate switch (canframelen's approximation): the data phase is
  ``6 + CRC + 8 n`` bits (BRS/CRC delimiter 1, ESI 1, DLC 4, CRC 17 bits up to 16 data bytes
  and 21 above, the data) at the data bit rate; the rest of the frame, ``12 + id bits``
  (SOF, id, RRS, IDE, FDF, res, ACK slot and delimiter, EOF, IFS), at the nominal rate. Each
  part is multiplied by 5/4 and rounded **up** to whole bits (canframelen rounds the total
  down and subtracts; the difference is at most one bit per phase, ours is the larger).
  An 8-byte FD frame at 1/5 Mbit/s: ``ceil(23 * 5/4) = 29`` bits at 1 Mbit/s plus
  ``ceil(87 * 5/4) = 109`` bits at 5 Mbit/s = 50.8 us.
* CAN FD without bit rate switch: the whole ``29 + CRC + 8 n`` (11-bit id) at the nominal rate.

One control cycle is the profile's cyclic messages plus the worst-case number of heartbeats
that can fall in one cycle (:func:`hil.protocol.schedule.heartbeats_per_cycle_worst`). The load
is ``bus time per cycle * rate``; the design limit is :data:`LOAD_LIMIT` (70 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hil.errors import ConfigError, EncodeError
from hil.protocol.codec import Protocol
from hil.protocol.layout import MessageLayout
from hil.protocol.profiles import Profile
from hil.protocol.schedule import heartbeat_period_cycles, heartbeats_per_cycle_worst

LOAD_LIMIT = 0.70
"""Highest worst-case bus load accepted for a profile at its control rate."""

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_STUFF_NUM, _STUFF_DEN = 5, 4


def _ceil_stuffed(bits: int) -> int:
    return -(-bits * _STUFF_NUM // _STUFF_DEN)


@dataclass(frozen=True)
class FrameBits:
    """Worst-case bits of one frame: ``nominal_bits`` at the nominal rate, ``data_bits`` at the
    data rate (0 for classical frames and FD frames without bit rate switch)."""

    nominal_bits: int
    data_bits: int = 0

    def time_s(self, bitrate_bit_s: float, data_bitrate_bit_s: float) -> float:
        return self.nominal_bits / bitrate_bit_s + self.data_bits / data_bitrate_bit_s


def classical_frame_bits(data_bytes: int, *, extended_id: bool = False) -> int:
    """Worst-case bits on the wire of a classical data frame with ``data_bytes`` bytes."""
    if not 0 <= data_bytes <= 8:
        raise ConfigError(f"classical CAN frame length {data_bytes!r} is outside 0..8 bytes")
    stuffable = (54 if extended_id else 34) + 8 * data_bytes
    return stuffable + 13 + (stuffable - 1) // 4


def fd_frame_bits(data_bytes: int, *, extended_id: bool = False, brs: bool = True) -> FrameBits:
    """Worst-case bits of a CAN FD frame with ``data_bytes`` bytes (a valid FD length)."""
    if data_bytes not in FD_LENGTHS:
        raise ConfigError(f"CAN FD frame length {data_bytes!r} is not one of {FD_LENGTHS}")
    crc_bits = 17 if data_bytes <= 16 else 21
    data_phase = 6 + crc_bits + 8 * data_bytes
    arbitration_phase = 12 + (29 if extended_id else 11)
    if not brs:
        return FrameBits(_ceil_stuffed(arbitration_phase + data_phase))
    return FrameBits(_ceil_stuffed(arbitration_phase), _ceil_stuffed(data_phase))


def frame_bits(layout: MessageLayout) -> FrameBits:
    """Worst-case bits of a DBC message (length and frame format from the DBC)."""
    if layout.is_fd:
        return fd_frame_bits(layout.length, brs=layout.bitrate_switch)
    return FrameBits(classical_frame_bits(layout.length))


@dataclass(frozen=True)
class FrameLoad:
    """One row of the budget: the frames of a message pattern in one cycle."""

    pattern: str
    names: tuple[str, ...]
    frame_ids: tuple[int, ...]
    length: int
    is_fd: bool
    bitrate_switch: bool
    bits: FrameBits
    count: int
    frame_time_s: float

    @property
    def time_s(self) -> float:
        """Bus time of these frames per cycle (worst case)."""
        return self.count * self.frame_time_s


@dataclass(frozen=True)
class BusLoad:
    """Worst-case bus budget of a profile at ``rate_hz``."""

    profile: Profile
    rate_hz: float
    frames: tuple[FrameLoad, ...]
    heartbeats_per_cycle: int
    cycle_time_s: float
    max_rate_hz: float
    limit: float = LOAD_LIMIT

    @property
    def load(self) -> float:
        """Fraction of the bus time used (worst case), at ``rate_hz``."""
        return self.cycle_time_s * self.rate_hz

    @property
    def frames_per_cycle(self) -> int:
        return sum(row.count for row in self.frames)

    @property
    def ok(self) -> bool:
        return self.load <= self.limit


def _rows(
    profile: Profile, protocol: Protocol, pattern: str, field: str, count: int | None
) -> list[FrameLoad]:
    try:
        layouts = protocol.expand(pattern)
    except EncodeError as exc:
        raise ConfigError(f"profile field '{field}': {pattern!r} names no DBC message") from exc
    rows: list[FrameLoad] = []
    for layout in layouts:
        if layout.is_fd and not profile.fd:
            raise ConfigError(
                f"profile field '{field}': message {layout.name} is a CAN FD frame in the DBC, "
                f"but bus.fd = false"
            )
        bits = frame_bits(layout)
        time_s = bits.time_s(profile.bitrate_bit_s, profile.data_bitrate_bit_s)
        key = (layout.length, layout.is_fd, layout.bitrate_switch)
        if rows and (rows[-1].length, rows[-1].is_fd, rows[-1].bitrate_switch) == key:
            last = rows[-1]
            rows[-1] = FrameLoad(
                pattern,
                (*last.names, layout.name),
                (*last.frame_ids, layout.frame_id),
                last.length,
                last.is_fd,
                last.bitrate_switch,
                bits,
                last.count + 1,
                time_s,
            )
        else:
            rows.append(
                FrameLoad(
                    pattern,
                    (layout.name,),
                    (layout.frame_id,),
                    layout.length,
                    layout.is_fd,
                    layout.bitrate_switch,
                    bits,
                    1,
                    time_s,
                )
            )
    if count is not None:  # heartbeats: the worst case per cycle, not one per leg
        longest = max(rows, key=lambda row: row.frame_time_s)
        rows = [
            FrameLoad(
                pattern,
                longest.names,
                longest.frame_ids,
                longest.length,
                longest.is_fd,
                longest.bitrate_switch,
                longest.bits,
                count,
                longest.frame_time_s,
            )
        ]
    return rows


def _cycle(profile: Profile, protocol: Protocol) -> tuple[tuple[FrameLoad, ...], int, float]:
    rows: list[FrameLoad] = []
    for pattern in profile.messages:
        rows.extend(_rows(profile, protocol, pattern, "cycle.messages", None))
    heartbeats = heartbeats_per_cycle_worst(profile, len(protocol.legs))
    rows.extend(
        _rows(profile, protocol, profile.heartbeat_message, "heartbeat.message", heartbeats)
    )
    return tuple(rows), heartbeats, sum(row.time_s for row in rows)


def _max_rate_hz(profile: Profile, protocol: Protocol, limit: float) -> float:
    # The heartbeats per cycle grow as the rate falls (staggered: 1 from 6 x the heartbeat rate
    # up). Start with the count of a very high rate and lower the rate until the count used for
    # the cycle time is the count at the resulting rate: the rates only decrease.
    # (dataclasses.replace: these rates are the search's, not a configuration's to validate)
    rate = 1e9
    heartbeats = heartbeats_per_cycle_worst(replace(profile, rate_hz=rate), len(protocol.legs))
    for _ in range(len(protocol.legs) + 2):
        _, used, cycle_s = _cycle(replace(profile, rate_hz=rate), protocol)
        rate = limit / cycle_s
        heartbeats = heartbeats_per_cycle_worst(replace(profile, rate_hz=rate), len(protocol.legs))
        if heartbeats <= used:
            break
    return rate


def bus_load(
    profile: Profile, rate_hz: float | None = None, *, protocol: Protocol | None = None
) -> BusLoad:
    """Worst-case budget of ``profile`` at ``rate_hz`` (default: the profile's rate)."""
    protocol = protocol if protocol is not None else Protocol.load()
    if rate_hz is not None:
        profile = profile.replace(rate_hz=rate_hz)
    rows, heartbeats, cycle_s = _cycle(profile, protocol)
    return BusLoad(
        profile=profile,
        rate_hz=profile.rate_hz,
        frames=rows,
        heartbeats_per_cycle=heartbeats,
        cycle_time_s=cycle_s,
        max_rate_hz=_max_rate_hz(profile, protocol, LOAD_LIMIT),
    )


def check_budget(
    profile: Profile, rate_hz: float | None = None, *, protocol: Protocol | None = None
) -> BusLoad:
    """:func:`bus_load`, raising :class:`ConfigError` when the load exceeds :data:`LOAD_LIMIT`.

    Call at loop start; the message names the field, the value, the load and the limit.
    """
    load = bus_load(profile, rate_hz, protocol=protocol)
    if not load.ok:
        p = load.profile
        bus = f"{p.bitrate_bit_s / 1e6:g} Mbit/s"
        if p.fd:
            bus += f" / {p.data_bitrate_bit_s / 1e6:g} Mbit/s data"
        raise ConfigError(
            f"profile '{p.name}': field 'cycle.rate_hz' = {load.rate_hz:g} Hz gives a worst-case "
            f"bus load of {load.load * 100:.2f} % ({load.cycle_time_s * 1e6:.1f} us of bus time "
            f"per {p.period_s * 1e6:.1f} us cycle, {load.frames_per_cycle} frames, {bus}), above "
            f"the {LOAD_LIMIT * 100:.0f} % limit; the highest rate within it is "
            f"{_floor1(load.max_rate_hz):.1f} Hz"
        )
    return load


def _floor1(value: float) -> float:
    """Round down to 0.1 (a highest rate must not be rounded up past the limit)."""
    return math.floor(value * 10) / 10


def _ids(frame_ids: tuple[int, ...]) -> str:
    if len(frame_ids) == 1:
        return f"0x{frame_ids[0]:03X}"
    return f"0x{frame_ids[0]:03X}..0x{frame_ids[-1]:03X}"


def format_report(load: BusLoad) -> str:
    """Human-readable budget: per-frame bits and times, cycle time, load, highest rate."""
    p = load.profile
    if p.fd:
        bus = (
            f"CAN FD, {p.bitrate_bit_s / 1e6:g} Mbit/s nominal, "
            f"{p.data_bitrate_bit_s / 1e6:g} Mbit/s data"
        )
    else:
        bus = f"classical CAN, {p.bitrate_bit_s / 1e6:g} Mbit/s"
    stagger = "staggered" if p.heartbeat_staggered else "not staggered"
    lines = [
        f"profile {p.name} ({p.source})",
        f"  {bus}; control rate {load.rate_hz:g} Hz (period {p.period_s * 1e6:.1f} us); "
        f"heartbeat {p.heartbeat_rate_hz:g} Hz per drive, {stagger}, every "
        f"{heartbeat_period_cycles(p)} cycles, at most {load.heartbeats_per_cycle} per cycle",
        f"  {'frame':<18} {'ids':<13} {'bytes':>5} {'format':<7} {'nominal bits':>12} "
        f"{'data bits':>9} {'us/frame':>9} {'per cycle':>9} {'us/cycle':>9}",
    ]
    for row in load.frames:
        fmt = ("FD+BRS" if row.bitrate_switch else "FD") if row.is_fd else "CAN"
        data_bits = str(row.bits.data_bits) if row.bits.data_bits else "-"
        lines.append(
            f"  {row.pattern:<18} {_ids(row.frame_ids):<13} {row.length:>5} {fmt:<7} "
            f"{row.bits.nominal_bits:>12} {data_bits:>9} {row.frame_time_s * 1e6:>9.2f} "
            f"{row.count:>9} {row.time_s * 1e6:>9.2f}"
        )
    verdict = "OK" if load.ok else "OVER THE LIMIT"
    lines += [
        f"  worst-case bus time per cycle: {load.cycle_time_s * 1e6:.2f} us "
        f"({load.frames_per_cycle} frames)",
        f"  bus load at {load.rate_hz:g} Hz: {load.load * 100:.2f} % "
        f"(limit {load.limit * 100:.0f} %): {verdict}",
        f"  highest control rate at <= {load.limit * 100:.0f} %: "
        f"{_floor1(load.max_rate_hz):.1f} Hz",
    ]
    return "\n".join(lines)
