"""What the realtime masters of :mod:`hil.runs.realtime` count per cycle, in fixed size
(:class:`CycleStats`: lateness, interval jitter, compute, the cycle's span, overruns, skipped
periods, deadline misses; :class:`MinuteWindows`: the first and the last minute of a figure),
and the paragraph the demo and the benchmarks print of them (:func:`realtime_summary`)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from hil.runs.rt_stats import Histogram, LatencyProbe

if TYPE_CHECKING:
    from hil.node.controller_node import ControllerNode
    from hil.runs.rt_process import GcControl


class MinuteWindows:
    """A per-cycle figure of the first minute of a run and of its last minute, in fixed size:
    one histogram for the first minute, and a ring of ``parts`` histograms of a
    ``minute_s / parts`` slice each, the oldest replaced as the run goes on (so "the last
    minute" is the last ``parts - 1`` slices and the current one: 50-60 s with the defaults).
    What a soak run compares (hil/runs/realtime.py statistics, ``make bench-soak``)."""

    def __init__(self, period_s: float, minute_s: float = 60.0, parts: int = 6) -> None:
        self.parts = parts
        self.part_cycles = max(1, round(minute_s / parts / period_s))
        self.first_cycles = self.part_cycles * parts
        self.first = Histogram()
        self._ring = [Histogram() for _ in range(parts)]
        self._n = 0

    def add(self, value_us: float) -> None:
        n = self._n
        self._n = n + 1
        if n < self.first_cycles:
            self.first.add(value_us)
        part, at = divmod(n, self.part_cycles)
        slot = part % self.parts
        if at == 0 and part >= self.parts:
            self._ring[slot] = Histogram()  # a new slice replaces the oldest
        self._ring[slot].add(value_us)

    def last(self) -> Histogram:
        """The last minute's histogram (the ring's slices merged)."""
        merged = Histogram()
        for part in self._ring:
            merged.merge(part)
        return merged

    def summary(self) -> dict[str, Any]:
        first, last = self.first.summary(), self.last().summary()
        change = {
            key: (last[key] / first[key] - 1.0) if first["n"] and first[key] else math.nan
            for key in ("p50", "p99")
        }
        return {"first_minute": first, "last_minute": last, "change": change}


class CycleStats:
    """What both masters count per cycle, in fixed-size histograms (microseconds)."""

    def __init__(self, period_s: float = 0.001) -> None:
        self.lateness = Histogram()  # SYNC time minus its deadline (or the kernel's stamp)
        self.interval = Histogram()  # |SYNC interval - period|
        self.compute = Histogram()  # time spent handling frames in a cycle
        self.compute_minutes = MinuteWindows(period_s)  # the same, first vs last minute
        self.cycle_span = Histogram()  # SYNC to the cycle's completion (all commands out)
        self.overruns = 0
        self.skipped = 0
        self.incomplete = 0
        self.last_late = math.nan

    def summary(
        self,
        node: ControllerNode,
        period_s: float,
        slope_s: float,
        *,
        source: str,
        policy: str,
        gc_control: GcControl,
        probe: LatencyProbe | None,
    ) -> dict[str, Any]:
        cycles_run = self.lateness.count
        total = cycles_run + self.skipped
        stats: dict[str, Any] = {
            "period_us": period_s * 1e6,
            "sync_source": source,
            "cycles_run": cycles_run,
            "sync_lateness_us": self.lateness.summary(),
            "interval_jitter_us": self.interval.summary(),
            "compute_us": self.compute.summary(),
            "compute_minutes_us": self.compute_minutes.summary(),
            "cycle_span_us": self.cycle_span.summary(),
            "overruns": self.overruns,
            "cycles_skipped": self.skipped,
            "deadline_misses": self.incomplete,
            "deadline_miss_fraction": self.incomplete / total if total else 0.0,
            "period_error_ppm": (slope_s / period_s - 1.0) * 1e6,
            "last_sync_late_us": self.last_late * 1e6,
            "legs": {
                leg: {
                    "feedback_missing": p.stats.feedback_missing,
                    "cycles_missed": p.stats.cycles_missed,
                    "neighbour_stale": p.stats.neighbour_stale,
                }
                for leg, p in node.ports.items()
            },
            "policy": policy,
            "gc": gc_control.summary(),
            "desired_trajectory": node.desired_rows.stats(),
        }
        if probe is not None:
            stats["latency"] = probe.summary()
        return stats


def realtime_summary(rt: dict[str, Any]) -> str:
    """One paragraph of a realtime master's statistics (what the demo and the bench print)."""
    lat = rt.get("latency", {}).get("sync_to_last_command_us", {})
    jit = rt["interval_jitter_us"]
    cmp_ = rt["compute_us"]
    return (
        f"realtime: {rt['cycles_run']} cycles run, {rt['cycles_skipped']} skipped "
        f"({rt['overruns']} overruns), {rt['deadline_misses']} deadline misses "
        f"({100 * rt['deadline_miss_fraction']:.2f} %); SYNC interval jitter p50/p99/max "
        f"{jit['p50']:.0f}/{jit['p99']:.0f}/{jit['max']:.0f} us; SYNC to last command "
        f"{lat.get('p50', math.nan):.0f}/{lat.get('p99', math.nan):.0f}/"
        f"{lat.get('max', math.nan):.0f} us; controller compute {cmp_['p50']:.0f}/"
        f"{cmp_['p99']:.0f}/{cmp_['max']:.0f} us"
    )
