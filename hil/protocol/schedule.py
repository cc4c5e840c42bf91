"""What is sent in control cycle k: the cyclic frames of a profile and the staggered heartbeats.

Heartbeat schedule: every drive sends its heartbeat once per ``P`` control cycles, with
``P = max(1, round(rate_hz / heartbeat_rate_hz))`` (the producer time is ``P / rate_hz``, 100 ms
at 10 Hz when ``rate_hz`` is a multiple of 10). Leg ``i`` of ``n`` sends in the cycles ``k``
with ``k mod P == (i - 1) * P // n``, so the six heartbeats are spread evenly over the period
and at most ``ceil(n / P)`` fall in one cycle -- one for any rate of at least ``n`` times the
heartbeat rate (60 Hz at 10 Hz). Unstaggered (``staggered = false``: drives with their own
timers), all ``n`` may coincide, and the bus budget takes that worst case.
"""

from __future__ import annotations

import math

from hil.errors import ConfigError
from hil.protocol.codec import Protocol
from hil.protocol.profiles import Profile


def heartbeat_period_cycles(profile: Profile) -> int:
    """Control cycles between two heartbeats of one drive."""
    return max(1, round(profile.rate_hz / profile.heartbeat_rate_hz))


def heartbeat_phase(leg: int, legs: int, period_cycles: int) -> int:
    """The cycle (mod ``period_cycles``) in which leg ``leg`` (1-based, of ``legs``) sends."""
    if not 1 <= leg <= legs:
        raise ConfigError(f"heartbeat schedule: leg {leg!r} is outside 1..{legs}")
    return (leg - 1) * period_cycles // legs


def heartbeat_due(profile: Profile, leg: int, cycle: int, legs: int = 6) -> bool:
    """True when drive ``leg`` sends its heartbeat in control cycle ``cycle``.

    Unstaggered profiles model the worst case: every drive in the same cycle (phase 0).
    """
    period = heartbeat_period_cycles(profile)
    phase = heartbeat_phase(leg, legs, period) if profile.heartbeat_staggered else 0
    return cycle % period == phase


def heartbeats_per_cycle_worst(profile: Profile, legs: int = 6) -> int:
    """Most heartbeats that can fall in one control cycle under this profile."""
    if not profile.heartbeat_staggered:
        return legs
    period = heartbeat_period_cycles(profile)
    if period >= legs:
        return 1
    return math.ceil(legs / period)


def cycle_messages(profile: Profile, protocol: Protocol, cycle: int) -> tuple[str, ...]:
    """Names of the frames of control cycle ``cycle`` in send order (heartbeats last)."""
    names = [lay.name for pattern in profile.messages for lay in protocol.expand(pattern)]
    legs = len(protocol.legs)
    for leg in protocol.legs:
        if heartbeat_due(profile, leg, cycle, legs):
            names.append(profile.heartbeat_message.format(leg=leg))
    return tuple(names)
