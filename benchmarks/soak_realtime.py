"""The realtime half of ``make bench-soak``: the master's own counters read while the run goes
on (:attr:`hil.runs.realtime.RealtimeOptions.watch` hands over its ``CycleStats`` and node),
per sample and per minute. See :mod:`benchmarks.soak_bench`.

Per sample (``--sample-s``): SYNC cycles run, deadline misses (cycles closed at the deadline
with feedback missing), overruns and the periods they skipped, late wake-ups (a SYNC sent more
than ``LATE_US`` after its deadline), the SYNC lateness p99/max and the controller's compute
p50/p99 of the slice (from the differences of the master's cumulative histograms: nothing is
added to the loop), and the monitor's trips so far. Per minute the same, summed, and the
verdict: "no trip" while the run goes on, its end phase where it ended.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hil.runs.realtime import CycleStats
from hil.runs.rt_stats import Histogram

LATE_US = 1000.0


def window(now: Histogram, before: tuple[float, list[int]]) -> Histogram:
    """The values added to ``now`` since its bins were ``before`` (bin upper edges)."""
    width, counts = now.bins()
    diff = {str(i): c - before[1][i] for i, c in enumerate(counts) if c - before[1][i]}
    n = sum(diff.values())
    top = max((int(i) for i in diff), default=0)
    low = min((int(i) for i in diff), default=0)
    return Histogram.from_dict(
        {
            "bin_us": width,
            "max_us": (len(counts) - 1) * width,
            "bins": diff,
            "n": n,
            "mean": math.nan,
            "max": (top + 1) * width,
            "min": low * width,
        }
    )


def above(hist: Histogram, value_us: float) -> int:
    """How many of the values lie in bins wholly above ``value_us``."""
    width, counts = hist.bins()
    return sum(counts[math.ceil(value_us / width) :])


@dataclass
class Counters:
    cycles: int = 0
    misses: int = 0
    overruns: int = 0
    skipped: int = 0
    late: int = 0
    lateness_max_us: float = 0.0

    def add(self, other: Counters) -> None:
        self.cycles += other.cycles
        self.misses += other.misses
        self.overruns += other.overruns
        self.skipped += other.skipped
        self.late += other.late
        self.lateness_max_us = max(self.lateness_max_us, other.lateness_max_us)

    def line(self) -> str:
        return (
            f"{self.cycles:6d} SYNCs, {self.misses:4d} deadline misses, {self.overruns:3d} "
            f"overruns ({self.skipped} periods skipped), {self.late:4d} late > "
            f"{LATE_US / 1000:g} ms (max {self.lateness_max_us / 1000:.1f} ms)"
        )


@dataclass
class Watch:
    """Handed to the master (``RealtimeOptions.watch``); read by the sampler thread."""

    stats: CycleStats | None = None
    node: Any = None
    _late: tuple[float, list[int]] = (5.0, [])
    _compute: tuple[float, list[int]] = (5.0, [])
    _last: Counters = field(default_factory=Counters)
    minute: Counters = field(default_factory=Counters)
    minutes: list[str] = field(default_factory=list)  # one line a minute
    first_trip_minute: float | None = None

    def __call__(self, stats: CycleStats, node: Any) -> None:
        self.stats, self.node = stats, node
        self._late, self._compute = stats.lateness.bins(), stats.compute.bins()

    def trips(self) -> int:
        return int(self.node.monitor.trips.total) if self.node is not None else 0

    def sample(self) -> str:
        """The slice since the last call, as one line (added to the minute)."""
        c = self.stats
        if c is None:
            return "  (the master has not started)"
        late = window(c.lateness, self._late)
        compute = window(c.compute, self._compute)
        self._late, self._compute = c.lateness.bins(), c.compute.bins()
        now = Counters(c.lateness.count, c.incomplete, c.overruns, c.skipped)
        part = Counters(
            now.cycles - self._last.cycles,
            now.misses - self._last.misses,
            now.overruns - self._last.overruns,
            now.skipped - self._last.skipped,
            above(late, LATE_US),
            late.max if late.count else 0.0,
        )
        self._last = now
        self.minute.add(part)
        cs = compute.summary()
        return (
            f"  {part.line()}, compute p50/p99 {cs['p50']:.0f}/{cs['p99']:.0f} us, "
            f"trips {self.trips()}"
        )

    def close_minute(self, minute: int, running: bool) -> str:
        """The minute's line and verdict; a new minute begins."""
        trips = self.trips()
        if trips and self.first_trip_minute is None:
            self.first_trip_minute = minute
        verdict = f"{trips} trips" if trips else ("no trip" if running else "no trip (run ended)")
        line = f"minute {minute:2d}: {self.minute.line()}; {verdict}"
        self.minutes.append(line)
        self.minute = Counters()
        return line
