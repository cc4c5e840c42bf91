"""What ``make bench-soak`` measures in a run, in O(1) per cycle: the cycle clock (the
controller's per-command hook) with its reference bursts, the garbage collector's pauses by
generation, the process's RSS and CPU time. See :mod:`benchmarks.soak_bench`.

**The reference** (lock-step): this shared VM's speed drifts by up to half from one minute to
the next, so the long run's per-cycle wall time alone cannot show that the run's own cost is
flat. Every ``reference_every_s`` (default 5 s) the hook, between two cycles of the long run
(whose emulator thread waits for the next SYNC, GIL released), runs a *fresh* pair of the same
kind (``run_controller`` + ``serve_emulator`` in a thread, a new virtual channel, the same law
and profile) for ``reference_cycles`` (default 300) and times its cycles the same way. Both are
measured in the same process, within seconds of each other: the machine's speed is in both, the
long run's accumulated state only in the long run. The ratio of the two per window is what is
compared, first minute against last minute. What the ratio cannot see is what slows the
fresh pair as much as the long run (the process's heap, for the collector): that is what the
GC pauses and the number of objects the collector tracks are for.
"""

from __future__ import annotations

import gc
import math
import os
import resource
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import replace
from typing import Any

from hil.controllers.base import LegUnit
from hil.runs.lockstep import BusConfig, LoopConfig
from hil.runs.processes import ProcessStats, run_controller, serve_emulator
from hil.runs.realtime import RealtimeOptions, prepare_process, warm_up
from hil.runs.rt_stats import Histogram

_PAGE = os.sysconf("SC_PAGE_SIZE")
MINUTE_S = 60.0
GENERATIONS = (0, 1, 2)


def rss_mb() -> float:
    """Resident set size of this process (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE / 1e6


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cycle_histogram() -> Histogram:
    return Histogram(bin_us=5.0, max_us=20_000.0)


def pause_histogram() -> Histogram:
    return Histogram(bin_us=5.0, max_us=200_000.0)


class CycleClock:
    """The controller's per-command hook: counts the trajectory's cycles and, in lock-step
    (``timed``), the wall time from one cycle's last command to the next one's (a cycle's
    whole cost: the SYNC, the drives, the plant, the six units' law and frames).

    With ``reference`` (a :class:`Reference`), every ``reference.every_s`` it runs a burst of
    the reference between two cycles (that gap is not timed) into ``ref_slice``, and counts
    the objects the collector tracks (``tracked``)."""

    def __init__(self, *, timed: bool = True, reference: Reference | None = None) -> None:
        self.cycles = 0
        self.timed = timed
        self.slice = cycle_histogram()
        self.ref_slice = cycle_histogram()
        self.around_slice = cycle_histogram()  # the run's cycles around the slice's bursts
        self.reference = reference
        self.in_reference = False  # the GC pauses of a burst are not the long run's
        self.tracked = len(gc.get_objects())
        self._last: float | None = None
        self._next_ref = time.monotonic() + (reference.every_s if reference else 0.0)
        half = reference.cycles // 2 if reference else 1
        self._recent: deque[float] = deque(maxlen=half)  # the run's last cycles
        self._before: list[float] = []
        self._after: list[float] | None = None  # the run's cycles since the burst
        self._burst: list[float] = []
        self.ratios: dict[str, list[float]] = {"p50": [], "p99": []}

    def __call__(self, cycle: int, step: int, leg: int, force_n: float, unit: LegUnit) -> None:
        if leg != 6:
            return
        self.cycles += 1
        if not self.timed:
            return
        now = time.perf_counter()
        if self._last is not None:
            us = (now - self._last) * 1e6
            self.slice.add(us)
            if self.reference is not None:
                self._around(us)
        self._last = now
        ref = self.reference
        if ref is not None and self._after is None and time.monotonic() >= self._next_ref:
            self.in_reference = True
            try:
                self._burst = ref.burst()
                for us in self._burst:
                    self.ref_slice.add(us)
                self.tracked = len(gc.get_objects())
            finally:
                self.in_reference = False
            self._before, self._after = list(self._recent), []
            self._next_ref = time.monotonic() + ref.every_s
            self._last = time.perf_counter()  # the burst's gap is not a cycle of the run

    def _around(self, us: float) -> None:
        """The run's cycles just before a burst and just after it, against the burst."""
        self._recent.append(us)
        after = self._after
        if after is None:
            return
        after.append(us)
        if len(after) < len(self._before):
            return
        run = self._before + after
        for us in run:
            self.around_slice.add(us)
        for key, q in (("p50", 0.5), ("p99", 0.99)):
            self.ratios[key].append(quantile(run, q) / quantile(self._burst, q))
        self._after = None

    def take(self) -> tuple[Histogram, Histogram, Histogram, dict[str, list[float]]]:
        """The slice's histograms (the run's, the bursts', the run's cycles around the
        bursts) and its bursts' ratios (the run's cycles around a burst over the burst's, p50
        and p99); fresh ones for the next slice."""
        got = self.slice, self.ref_slice, self.around_slice, self.ratios
        self.slice, self.ref_slice = cycle_histogram(), cycle_histogram()
        self.around_slice = cycle_histogram()
        self.ratios = {"p50": [], "p99": []}
        return got


def quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


class Reference:
    """A fresh pair of the long run's kind, ``cycles`` trajectory cycles per burst, timed by a
    :class:`CycleClock` of its own (its first ``skip`` cycles, the start, left out)."""

    def __init__(self, controller: str, cycles: int = 300, every_s: float = 5.0) -> None:
        self.controller, self.cycles, self.every_s = controller, cycles, every_s
        self.skip = 20
        self.bursts = 0

    def burst(self) -> list[float]:
        """The wall time of each of the burst's cycles (us)."""
        clock = _Recording(self.skip)
        cfg = LoopConfig(controller=self.controller, duration_s=(self.cycles + self.skip) * 1e-3)
        pair(cfg, clock, False, quiet=True)
        self.bursts += 1
        return clock.values


class _Recording:
    """A burst's hook: the wall time of each cycle after the first ``skip``."""

    def __init__(self, skip: int) -> None:
        self.skip, self.cycles = skip, 0
        self.values: list[float] = []
        self._last = 0.0

    def __call__(self, cycle: int, step: int, leg: int, force_n: float, unit: LegUnit) -> None:
        if leg != 6:
            return
        self.cycles += 1
        now = time.perf_counter()
        if self.cycles > self.skip:
            self.values.append((now - self._last) * 1e6)
        self._last = now


class GcPauses:
    """Every collection's pause (``gc.callbacks``, in the thread that collects), by
    generation, in O(1) per collection: per generation a histogram of the first minute, a
    ring of ``60 / slice_s`` slice histograms (the last minute), and the current slice's
    count and maximum. Collections during a reference burst (``clock.in_reference``) are
    counted apart (``in_reference``)."""

    def __init__(self, slice_s: float = 10.0, clock: CycleClock | None = None) -> None:
        self.slice_s = slice_s
        self.clock = clock
        self.t0 = time.monotonic()
        self.first = [pause_histogram() for _ in GENERATIONS]
        parts = max(1, round(MINUTE_S / slice_s))
        self._ring = [[pause_histogram() for _ in GENERATIONS] for _ in range(parts)]
        self._epochs = [-1] * parts
        self.n = [0, 0, 0]
        self.max_us = 0.0
        self.in_reference = 0
        self._started = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        now = time.perf_counter()
        if phase == "start":
            self._started = now
            return
        if self.clock is not None and self.clock.in_reference:
            self.in_reference += 1
            return
        pause = (now - self._started) * 1e6
        gen = int(info.get("generation", 2))
        t = time.monotonic() - self.t0
        if t <= MINUTE_S:
            self.first[gen].add(pause)
        epoch = int(t // self.slice_s)
        slot = epoch % len(self._ring)
        if self._epochs[slot] != epoch:  # a new slice replaces the oldest
            self._ring[slot] = [pause_histogram() for _ in GENERATIONS]
            self._epochs[slot] = epoch
        self._ring[slot][gen].add(pause)
        self.n[gen] += 1
        self.max_us = max(self.max_us, pause)

    def take(self) -> tuple[list[int], float]:
        """The slice's counts by generation and its longest pause (us), reset."""
        got = (self.n, self.max_us)
        self.n, self.max_us = [0, 0, 0], 0.0
        return got

    def last(self) -> list[Histogram]:
        """The last minute by generation (the ring's slices, merged)."""
        out = [pause_histogram() for _ in GENERATIONS]
        for part in self._ring:
            for gen in GENERATIONS:
                out[gen].merge(part[gen])
        return out


def pair(
    cfg: LoopConfig,
    hook: Any,
    realtime: bool,
    rt_priority: int | None = None,
    *,
    watch: Any = None,
    quiet: bool = False,
) -> tuple[ProcessStats, Any]:
    """Controller (SYNC master, six legs) here, the emulator in a thread, on one channel."""
    cfg = replace(cfg, bus=BusConfig("virtual", f"soak-{uuid.uuid4().hex[:12]}"))
    opts = RealtimeOptions(rt_priority=rt_priority, watch=watch)
    inner = opts
    if realtime:
        prepare_process(opts, lambda line: print(line, file=sys.stderr))
        warm_up(cfg)
        inner = replace(opts, warm_up=False, rt_priority=None)  # applied to the process
    emulator: list[Any] = []
    say = (lambda line: None) if quiet else print

    def emulate() -> None:
        try:
            emulator.append(
                serve_emulator(cfg, realtime=realtime, options=inner, timeout_s=20.0, say=say)
            )
        except BaseException as exc:  # reported by the caller
            emulator.append(exc)

    thread = threading.Thread(target=emulate, name="emulator", daemon=True)
    thread.start()
    try:
        ctl = run_controller(
            cfg, realtime=realtime, options=inner, on_command=hook, timeout_s=20.0, say=say
        )
    finally:
        thread.join(30.0)
    return ctl, emulator[0] if emulator else None
