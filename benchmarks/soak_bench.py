"""Soak benchmark: memory and per-cycle cost over a long run. Prints figures, asserts nothing.

Run: ``make bench-soak`` (``python -m benchmarks.soak_bench``). Options:

* ``--minutes N`` (default 10): how long the run lasts, in wall-clock minutes;
* ``--realtime``: a wall-clock run instead of lock-step, at ``--rate-hz`` (default 500, the
  highest rate this machine's demo holds, README "Wall-clock time");
* ``--controller NAME`` (default fafs): the law (fafs holds the paper's trajectory at 1 kHz and
  500 Hz; at 250 Hz only pid does, lock-step included);
* ``--rt-priority N``: realtime, SCHED_FIFO where the OS permits it;
* ``--sample-s S`` (default 10): the sampling period;
* ``--lengths 2,16,40``: instead, the issue's measurement: lock-step runs of these trajectory
  lengths (s) one after the other in this process, the RSS after each (it uses nothing but
  ``run_controller`` and ``serve_emulator``, so it runs on older commits too).

**Lock-step** (default): what ``hil run`` + ``hil emulate`` are, in one process as the issue
measured it: :func:`hil.runs.processes.run_controller` (the SYNC master and the six leg units, fafs,
the default FD profile at 1 kHz) and :func:`hil.runs.processes.serve_emulator` in a thread, on a
fresh python-can virtual channel, with the paper's trajectory held after 5 s for as long as the
run lasts (the duration is set from a short calibration run so that the run takes about
``--minutes``). **Realtime**: the same pair in wall-clock time (``--realtime`` of both: the
master's fixed-rate loop and the drives' own clock, with the default process levers), for
``--minutes`` of trajectory.

Every ``--sample-s`` seconds a sampler thread prints: the process's resident memory (RSS, from
``/proc/self/statm``; no tracemalloc, which would slow the run several times); the cycles run
in the slice; the CPU time per cycle of the process (both participants);
in lock-step the wall time per cycle (SYNC to SYNC of the trajectory, from the controller's
per-command hook) p50/p99/max; the garbage collector's pauses in the slice (``gc.callbacks``,
every collection, automatic or the realtime loop's in slack): count and max. At the end: the
RSS slope in MB per hour (least squares over the samples, also without the first minute), the
first-minute against the last-minute per-cycle cost (lock-step: wall per cycle; realtime: the
controller's compute per cycle from the loop's own statistics, ``compute_minutes_us``) and
GC pauses, and the run's verdict (its end phase, trips, deadline misses).

The bench keeps a fixed amount of its own: one histogram for the first minute, a ring of
the last minute's slices, one line per sample.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import resource
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

from hil.controllers.base import LegUnit
from hil.runs.lockstep import BusConfig, LoopConfig, prepare
from hil.runs.processes import ProcessStats, run_controller, serve_emulator
from hil.runs.realtime import RealtimeOptions, prepare_process, realtime_summary, warm_up
from hil.runs.rt_stats import Histogram

_PAGE = os.sysconf("SC_PAGE_SIZE")
MINUTE_S = 60.0


def rss_mb() -> float:
    """Resident set size of this process (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE / 1e6


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class CycleClock:
    """The controller's per-command hook: counts the trajectory's cycles and, in lock-step
    (``timed``), the wall time from one cycle's last command to the next one's (a cycle's
    whole cost: the SYNC, the drives, the plant, the six units' law and frames)."""

    def __init__(self, *, timed: bool = True) -> None:
        self.cycles = 0
        self.timed = timed
        self.slice = self.histogram()
        self._last: float | None = None

    @staticmethod
    def histogram() -> Histogram:
        return Histogram(bin_us=5.0, max_us=20_000.0)

    def __call__(self, cycle: int, step: int, leg: int, force_n: float, unit: LegUnit) -> None:
        if leg != 6:
            return
        self.cycles += 1
        if not self.timed:
            return
        now = time.perf_counter()
        if self._last is not None:
            self.slice.add((now - self._last) * 1e6)
        self._last = now

    def take(self) -> Histogram:
        """The slice's histogram, and a fresh one for the next slice."""
        got, self.slice = self.slice, self.histogram()
        return got


class GcPauses:
    """Every collection's pause (``gc.callbacks``, in the thread that collects), in O(1) per
    collection: a histogram of the first minute, a ring of six 10 s histograms (the last
    minute, allocated at the start), the current slice's count and maximum."""

    def __init__(self, slice_s: float = 10.0) -> None:
        self.slice_s = slice_s
        self.t0 = time.monotonic()
        self.first = Histogram(bin_us=5.0, max_us=200_000.0)
        parts = max(1, round(MINUTE_S / slice_s))
        self._ring = [Histogram(bin_us=5.0, max_us=200_000.0) for _ in range(parts)]
        self._epochs = [-1] * parts
        self.n = 0
        self.max_us = 0.0
        self._started = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        now = time.perf_counter()
        if phase == "start":
            self._started = now
            return
        pause = (now - self._started) * 1e6
        t = time.monotonic() - self.t0
        if t <= MINUTE_S:
            self.first.add(pause)
        epoch = int(t // self.slice_s)
        slot = epoch % len(self._ring)
        if self._epochs[slot] != epoch:  # a new slice replaces the oldest
            self._ring[slot] = Histogram(bin_us=5.0, max_us=200_000.0)
            self._epochs[slot] = epoch
        self._ring[slot].add(pause)
        self.n += 1
        self.max_us = max(self.max_us, pause)

    def take(self) -> tuple[int, float]:
        """The slice's count and maximum pause (us), reset for the next slice."""
        got = (self.n, self.max_us)
        self.n, self.max_us = 0, 0.0
        return got

    def last(self) -> Histogram:
        """The last minute (the ring's slices, merged)."""
        out = Histogram(bin_us=5.0, max_us=200_000.0)
        for part in self._ring:
            out.merge(part)
        return out


@dataclass
class Sample:
    t_s: float
    rss_mb: float
    cycles: int
    cpu_us_per_cycle: float
    wall: dict[str, float] | None
    gc: tuple[int, float]


class Sampler(threading.Thread):
    """Every ``period_s``: RSS, cycles, CPU per cycle, GC pauses and (lock-step) the slice's
    wall per cycle, printed. Keeps (time, RSS) per sample, the first minute's wall histogram
    and a ring of the last minute's slices, allocated in full at the start (so that the
    bench's own memory does not grow in the first minute either). In a realtime run it reads
    counters only: any Python work of its own would hold the GIL against the loop."""

    def __init__(self, clock: CycleClock, pauses: GcPauses, period_s: float) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.clock, self.pauses, self.period_s = clock, pauses, period_s
        self.points: list[tuple[float, float]] = []  # (t_s, RSS MB)
        self.p50s: list[tuple[float, float]] = []  # (t_s, the slice's wall per cycle p50)
        self.first = CycleClock.histogram()
        ring = max(1, round(MINUTE_S / period_s))
        self.last: deque[Histogram] = deque(
            (CycleClock.histogram() for _ in range(ring)), maxlen=ring
        )
        self.cpu_first: list[float] = [0.0, 0.0]  # CPU s, cycles of the first minute
        self.cpu_last: deque[tuple[float, int]] = deque([(0.0, 0)] * ring, maxlen=ring)
        self._halt = threading.Event()
        self.t0 = time.monotonic()

    def run(self) -> None:
        cycles, cpu = self.clock.cycles, cpu_s()
        while not self._halt.wait(self.period_s):
            cycles, cpu = self.sample(cycles, cpu)

    def sample(self, cycles0: int, cpu0: float) -> tuple[int, float]:
        cycles, cpu = self.clock.cycles, cpu_s()
        t = time.monotonic() - self.t0
        n = cycles - cycles0
        wall = None
        if self.clock.timed:
            hist = self.clock.take()
            wall = hist.summary()
            if wall["n"]:
                self.p50s.append((t, wall["p50"]))
            if t <= MINUTE_S + 1e-6:
                self.first.merge(hist)
            self.last.append(hist)
        s = Sample(
            t, rss_mb(), n, (cpu - cpu0) / n * 1e6 if n else math.nan, wall, self.pauses.take()
        )
        self.points.append((s.t_s, s.rss_mb))
        if t <= MINUTE_S + 1e-6:
            self.cpu_first[0] += cpu - cpu0
            self.cpu_first[1] += n
        self.cpu_last.append((cpu - cpu0, n))
        print(_line(s), flush=True)
        return cycles, cpu

    def stop(self) -> None:
        self._halt.set()
        self.join()


def _line(s: Sample) -> str:
    w = s.wall
    wall = ""
    if w is not None:
        wall = (
            f"  wall/cycle p50/p99/max {w['p50']:5.0f}/{w['p99']:5.0f}/{w['max']:6.0f} us"
            if w["n"]
            else "  wall/cycle -"
        )
    n, longest = s.gc
    pauses = f"GC {n:4d} pauses, max {longest:6.0f} us" if n else "GC    0 pauses"
    return (
        f"t {s.t_s:6.0f} s  RSS {s.rss_mb:7.1f} MB  {s.cycles:6d} cycles  "
        f"CPU {s.cpu_us_per_cycle:6.0f} us/cycle{wall}  {pauses}"
    )


def slope_mb_per_hour(points: list[tuple[float, float]], after_s: float = 0.0) -> float:
    """Least-squares slope of RSS (or any figure) over time, per hour (samples after
    ``after_s``)."""
    pts = [(t, rss) for t, rss in points if t > after_s]
    if len(pts) < 2:
        return math.nan
    n = len(pts)
    mt = sum(t for t, _ in pts) / n
    mr = sum(r for _, r in pts) / n
    den = sum((t - mt) ** 2 for t, _ in pts)
    return sum((t - mt) * (r - mr) for t, r in pts) / den * 3600.0 if den else math.nan


def _pair(
    cfg: LoopConfig, hook: CycleClock, realtime: bool, rt_priority: int | None = None
) -> tuple[ProcessStats, Any]:
    """Controller (SYNC master, six legs) here, the emulator in a thread, on one channel."""
    cfg = replace(cfg, bus=BusConfig("virtual", f"soak-{uuid.uuid4().hex[:12]}"))
    opts = RealtimeOptions(rt_priority=rt_priority)
    inner = opts
    if realtime:
        prepare_process(opts, lambda line: print(line, file=sys.stderr))
        warm_up(cfg)
        inner = replace(opts, warm_up=False, rt_priority=None)  # applied to the process
    emulator: list[Any] = []

    def emulate() -> None:
        try:
            emulator.append(serve_emulator(cfg, realtime=realtime, options=inner, timeout_s=20.0))
        except BaseException as exc:  # reported by the caller
            emulator.append(exc)

    thread = threading.Thread(target=emulate, name="emulator", daemon=True)
    thread.start()
    try:
        ctl = run_controller(
            cfg, realtime=realtime, options=inner, on_command=hook, timeout_s=20.0, say=print
        )
    finally:
        thread.join(30.0)
    return ctl, emulator[0] if emulator else None


class _Stopwatch(CycleClock):
    """The calibration's hook: the wall time of the trajectory's cycles only (no start-up)."""

    def __init__(self) -> None:
        super().__init__()
        self.first: float | None = None
        self.last = 0.0

    def __call__(self, cycle: int, step: int, leg: int, force_n: float, unit: LegUnit) -> None:
        super().__call__(cycle, step, leg, force_n, unit)
        if leg == 6:
            self.last = time.perf_counter()
            if self.first is None:
                self.first = self.last


def _calibrate(controller: str) -> float:
    """Wall seconds per lock-step cycle of the pair (a 10 s run after a short warm one); on
    a shared machine the rate moves with the load, so the run takes *about* the minutes."""
    _pair(LoopConfig(controller=controller, duration_s=0.3), CycleClock(), False)
    watch = _Stopwatch()
    _pair(LoopConfig(controller=controller, duration_s=10.0), watch, False)
    if watch.first is None or watch.cycles < 2:
        return 0.001
    return (watch.last - watch.first) / (watch.cycles - 1)


def _pct(a: float, b: float) -> str:
    return f"{100.0 * (b / a - 1.0):+.1f} %" if a and a == a and b == b else "-"


def _compare(label: str, first: dict[str, float], last: dict[str, float]) -> str:
    return (
        f"{label}: first minute p50/p99 {first['p50']:.0f}/{first['p99']:.0f} us, last minute "
        f"{last['p50']:.0f}/{last['p99']:.0f} us (p50 {_pct(first['p50'], last['p50'])}, "
        f"p99 {_pct(first['p99'], last['p99'])})"
    )


def _merged(ring: deque[Histogram]) -> Histogram:
    out = CycleClock.histogram()
    for part in ring:
        out.merge(part)
    return out


def _lengths(lengths: list[float], controller: str) -> None:
    """RSS after lock-step runs of the given trajectory lengths, one after the other."""
    print(f"lock-step {controller}, run_controller + serve_emulator (thread), 1 kHz: RSS after")
    for length in lengths:
        t = time.perf_counter()
        cfg = LoopConfig(controller=controller, duration_s=length)
        cfg = replace(cfg, bus=BusConfig("virtual", f"soak-{uuid.uuid4().hex[:12]}"))
        thread = threading.Thread(target=serve_emulator, args=(cfg,), daemon=True)
        thread.start()
        stats = run_controller(cfg)
        thread.join(30.0)
        print(
            f"{length:6g} s of trajectory: {stats.cycles} SYNC cycles in "
            f"{time.perf_counter() - t:.1f} s, RSS {rss_mb():.0f} MB",
            flush=True,
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.soak_bench")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--realtime", action="store_true")
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--controller", default="fafs")
    parser.add_argument("--rt-priority", type=int, default=None)
    parser.add_argument("--sample-s", type=float, default=10.0)
    parser.add_argument("--lengths", default=None, help="e.g. 2,16,40 (s): RSS after each")
    args = parser.parse_args(argv)
    if args.lengths:
        _lengths([float(x) for x in args.lengths.split(",")], args.controller)
        return
    wall_s = args.minutes * 60.0
    if args.realtime:
        cfg = LoopConfig(controller=args.controller, rate_hz=args.rate_hz, duration_s=wall_s)
        what = f"realtime at {args.rate_hz:g} Hz for {args.minutes:g} min of trajectory"
    else:
        per_cycle = _calibrate(args.controller)
        cycles = wall_s / per_cycle
        cfg = LoopConfig(controller=args.controller, duration_s=cycles * 0.001)  # 1 kHz
        what = (
            f"lock-step, {per_cycle * 1e6:.0f} us of wall per cycle (calibrated): "
            f"{cfg.duration_s:.0f} s of trajectory at 1 kHz for about {args.minutes:g} min"
        )
    print(
        f"soak: {args.controller}, fd-1M-8M, run_controller + serve_emulator (thread), {what}",
        flush=True,
    )
    t = time.perf_counter()
    prepare(replace(cfg, duration_s=3600.0))
    print(f"set-up (prepare) of a one-hour run: {(time.perf_counter() - t) * 1e3:.0f} ms")
    gc.collect()
    clock, pauses = CycleClock(timed=not args.realtime), GcPauses(args.sample_s)
    gc.callbacks.append(pauses)
    sampler = Sampler(clock, pauses, args.sample_s)
    sampler.start()
    t = time.perf_counter()
    try:
        ctl, emu = _pair(cfg, clock, args.realtime, args.rt_priority)
    finally:
        sampler.stop()
        gc.callbacks.remove(pauses)
    took = time.perf_counter() - t
    points = sampler.points
    print(f"\nran {took / 60:.1f} min, {ctl.cycles} SYNC cycles, {len(points)} samples")
    if points:
        print(
            f"RSS {points[0][1]:.1f} MB at the first sample, {points[-1][1]:.1f} MB at "
            f"the last; slope {slope_mb_per_hour(points):+.2f} MB/hour over all samples, "
            f"{slope_mb_per_hour(points, MINUTE_S):+.2f} MB/hour after the first minute "
            "(target < 5)"
        )
    last_wall = _merged(sampler.last)
    cpu_last = sum(c for c, _ in sampler.cpu_last), sum(n for _, n in sampler.cpu_last)
    cpu_first = sampler.cpu_first
    if cpu_first[1] and cpu_last[1]:
        a, b = cpu_first[0] / cpu_first[1] * 1e6, cpu_last[0] / cpu_last[1] * 1e6
        print(f"CPU per cycle (process): first minute {a:.0f} us, last {b:.0f} us ({_pct(a, b)})")
    if not args.realtime:
        print(_compare("wall per cycle", sampler.first.summary(), last_wall.summary()))
        p50s = sampler.p50s
        end = p50s[-1][0] if p50s else 0.0
        early = [p for t, p in p50s if t <= MINUTE_S + 1e-6]
        late = [p for t, p in p50s if t > end - MINUTE_S]
        if early and late:
            print(
                f"wall per cycle, the best 10 s slice's p50 (the least loaded): first minute "
                f"{min(early):.0f} us, last minute {min(late):.0f} us "
                f"({_pct(min(early), min(late))}); trend of the slices' p50 "
                f"{slope_mb_per_hour(p50s):+.0f} us/hour (range {min(p for _, p in p50s):.0f}-"
                f"{max(p for _, p in p50s):.0f} us)"
            )
    g1, g2 = pauses.first.summary(), pauses.last().summary()
    print(
        f"GC pauses: first minute {g1['n']} (max {g1['max']:.0f} us, p99 {g1['p99']:.0f}), "
        f"last minute {g2['n']} (max {g2['max']:.0f} us, p99 {g2['p99']:.0f})"
    )
    extra = ctl.extra
    trips = extra.get("monitor_trips") or []
    rate = args.rate_hz if args.realtime else 1000.0
    print(
        f"end: phase {extra.get('phase')} at SYNC cycle {ctl.cycles} "
        f"(minute {ctl.cycles / rate / 60:.1f} of the run), {len(trips)} monitor trips"
        + (f": {trips[0]}" if trips else "")
    )
    blocks = extra.get("desired_trajectory") or {}
    if blocks:
        print(
            f"desired trajectory: {blocks['steps']} steps in blocks of {blocks['block_steps']}, "
            f"{blocks['blocks_computed']} computed: "
            f"{blocks['blocks_computed'] - blocks['blocks_on_demand']} ahead in slack, "
            f"{blocks['blocks_on_demand']} when needed; the last block "
            f"{blocks['last_block_us']:.0f} us in all, its pieces "
            + ", ".join(f"{k[5:-9]} {v:.0f}" for k, v in blocks.items() if k.endswith("_piece_us"))
            + " us"
        )
    rt = extra.get("realtime")
    if rt is not None:
        minutes = rt["compute_minutes_us"]
        print(
            _compare(
                "controller compute per cycle", minutes["first_minute"], minutes["last_minute"]
            )
        )
        print(realtime_summary(rt))
    if isinstance(emu, BaseException):
        print(f"emulator: {type(emu).__name__}: {emu}")


if __name__ == "__main__":
    main()
