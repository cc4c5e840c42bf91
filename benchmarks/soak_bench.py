"""Soak benchmark: memory and per-cycle cost over a long run. Prints figures, asserts nothing.

Run: ``make bench-soak`` (``python -m benchmarks.soak_bench``). Options:

* ``--minutes N`` (default 10): how long the run lasts, in wall-clock minutes;
* ``--realtime``: a wall-clock run instead of lock-step, at ``--rate-hz`` (default 200: this
  host does not hold 1 kHz or 500 Hz, README "Wall-clock time"); the laws' gains are the
  1 kHz ones, so at 200 Hz only pid with ``--set Kp=1e6 --set Kd=2.25e4`` holds the paper's
  trajectory (at 100 Hz ``Kp=5e5 Kd=1.5e4``), lock-step included;
* ``--controller NAME`` (default fafs), ``--set KEY=VALUE`` (repeatable): the law, its settings;
* ``--rt-priority N``: realtime, SCHED_FIFO where the OS permits it;
* ``--sample-s S`` (default 10): the sampling period;
* ``--reference-cycles N`` (default 300), ``--reference-every-s S`` (default 5),
  ``--no-reference``: the lock-step reference bursts (:mod:`benchmarks.soak_probes`);
* ``--lengths 2,16,40``: instead, the issue's measurement: lock-step runs of these trajectory
  lengths (s) one after the other in this process, the RSS after each (it uses nothing but
  ``run_controller`` and ``serve_emulator``, so it runs on older commits too).

**Lock-step** (default): what ``hil run`` + ``hil emulate`` are, in one process as the issue
measured it: :func:`hil.runs.processes.run_controller` (the SYNC master and the six leg units,
the default FD profile at 1 kHz) and :func:`hil.runs.processes.serve_emulator` in a thread, on
a fresh python-can virtual channel, with the paper's trajectory held after 5 s for as long as
the run lasts (the duration is set from a short calibration run so that the run takes about
``--minutes``). Every 5 s a **reference burst** runs between two of its cycles: a fresh pair
of the same kind for 300 cycles, timed the same way; the run's wall per cycle in the 150
cycles before and the 150 after a burst, over the burst's, is a ratio in which the machine's
speed cancels (:mod:`benchmarks.soak_probes`). **Realtime**: the same pair in wall-clock time
(``--realtime`` of both: the master's fixed-rate loop and the drives' own clock, with the
default process levers), for ``--minutes`` of trajectory; the master's own counters are read
as it runs (:mod:`benchmarks.soak_realtime`).

Every ``--sample-s`` seconds a sampler thread prints: the process's resident memory (RSS, from
``/proc/self/statm``; no tracemalloc, which would slow the run several times); the cycles run
in the slice; the CPU time per cycle of the process (both participants); in lock-step the
wall time per cycle p50/p99 of the run and of the slice's bursts and the bursts' ratios, and
the objects the collector tracks; in realtime the master's deadline misses, overruns, late
wake-ups, SYNC lateness and compute of the slice and the monitor's trips, and every minute
the minute's verdict; the collector's pauses by generation (``gc.callbacks``). At the end: the
RSS slope in MB per hour (least squares over the samples, also without the first minute), the
first-minute against the last-minute per-cycle cost (lock-step: wall per cycle, and the
median of the bursts' ratios; realtime: the controller's compute per cycle from the loop's own
statistics, ``compute_minutes_us``), the GC figures and whether there is a step, and the
run's verdict (its end phase, trips, deadline misses; realtime: first and last minute).

The bench keeps a fixed amount of its own per cycle: histograms of the first minute, a ring
of the last minute's slices, one record per sample (six objects every 10 s: the tracked
objects' count includes them).
"""

from __future__ import annotations

import argparse
import gc
import math
import statistics
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

from benchmarks.soak_probes import (
    MINUTE_S,
    CycleClock,
    GcPauses,
    Reference,
    cpu_s,
    cycle_histogram,
    pair,
    rss_mb,
)
from benchmarks.soak_realtime import Watch
from hil.controllers.base import LegUnit
from hil.runs.lockstep import BusConfig, LoopConfig, prepare
from hil.runs.processes import run_controller, serve_emulator
from hil.runs.realtime import realtime_summary
from hil.runs.rt_stats import Histogram


@dataclass
class Sample:
    t_s: float
    rss_mb: float
    cycles: int
    cpu_us_per_cycle: float
    wall: dict[str, float] | None  # the long run's wall per cycle in the slice
    ref: dict[str, float] | None  # the reference's, in the same slice
    gc: tuple[list[int], float]  # collections by generation, longest pause
    tracked: int  # objects the collector tracks (lock-step: at the slice's last burst)
    ratios: dict[str, list[float]]  # per burst: the run's cycles around it over the burst's


class Sampler(threading.Thread):
    """Every ``period_s``: RSS, cycles, CPU per cycle, GC pauses and (lock-step) the slice's
    wall per cycle of the run and of the reference, printed; (realtime) the master's counters
    of the slice (:class:`benchmarks.soak_realtime.Watch`) and, every minute, the minute's
    verdict. Keeps one small record per sample and the first minute's histograms. In a
    realtime run it reads counters only: any Python work of its own would hold the GIL
    against the loop."""

    def __init__(
        self, clock: CycleClock, pauses: GcPauses, period_s: float, watch: Watch | None
    ) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.clock, self.pauses, self.period_s, self.watch = clock, pauses, period_s, watch
        self.samples: list[Sample] = []
        self.first = cycle_histogram()
        ring = max(1, round(MINUTE_S / period_s))
        self.last: deque[Histogram] = deque((cycle_histogram() for _ in range(ring)), maxlen=ring)
        # (around the bursts, the bursts): pooled over the first minute, a ring for the last
        self.pooled_first = (cycle_histogram(), cycle_histogram())
        self.pooled_last: deque[tuple[Histogram, Histogram]] = deque(maxlen=ring)
        self.cpu_first: list[float] = [0.0, 0.0]  # CPU s, cycles of the first minute
        self.cpu_last: list[tuple[float, int]] = []
        self._halt = threading.Event()
        self.t0 = time.monotonic()
        self._minute = 1

    def run(self) -> None:
        cycles, cpu = self.clock.cycles, cpu_s()
        while not self._halt.wait(self.period_s):
            cycles, cpu = self.sample(cycles, cpu)

    def sample(self, cycles0: int, cpu0: float) -> tuple[int, float]:
        cycles, cpu = self.clock.cycles, cpu_s()
        t = time.monotonic() - self.t0
        n = cycles - cycles0
        wall = ref = None
        ratios: dict[str, list[float]] = {"p50": [], "p99": []}
        if self.clock.timed:
            hist, refs, around, ratios = self.clock.take()
            wall, ref = hist.summary(), refs.summary()
            if t <= MINUTE_S + 1e-6:
                self.first.merge(hist)
                self.pooled_first[0].merge(around)
                self.pooled_first[1].merge(refs)
            self.last.append(hist)
            self.pooled_last.append((around, refs))
        s = Sample(
            t,
            rss_mb(),
            n,
            (cpu - cpu0) / n * 1e6 if n else math.nan,
            wall,
            ref,
            self.pauses.take(),
            self.clock.tracked,
            ratios,
        )
        self.samples.append(s)
        if t <= MINUTE_S + 1e-6:
            self.cpu_first[0] += cpu - cpu0
            self.cpu_first[1] += n
        self.cpu_last = [*self.cpu_last[-(round(MINUTE_S / self.period_s) - 1) :], (cpu - cpu0, n)]
        line = _line(s)
        if self.watch is not None:
            line += self.watch.sample()
        print(line, flush=True)
        if self.watch is not None and t >= self._minute * MINUTE_S - 1e-6:
            print(self.watch.close_minute(self._minute, running=True), flush=True)
            self._minute += 1
        return cycles, cpu

    def stop(self) -> None:
        self._halt.set()
        self.join()
        if self.watch is not None:
            print(f"t {time.monotonic() - self.t0:6.0f} s  (the end){self.watch.sample()}")
            if self.watch.minute.cycles:
                print(self.watch.close_minute(self._minute, running=False), flush=True)


def _line(s: Sample) -> str:
    w, r = s.wall, s.ref
    wall = ""
    if w is not None:
        wall = f"  wall/cycle p50/p99 {w['p50']:5.0f}/{w['p99']:5.0f} us" if w["n"] else "  wall -"
        if r is not None and r["n"] and s.ratios["p50"]:
            wall += (
                f", reference {r['p50']:5.0f}/{r['p99']:5.0f} us, ratio "
                f"{statistics.median(s.ratios['p50']):.3f}/{statistics.median(s.ratios['p99']):.3f}"
            )
    n, longest = s.gc
    pauses = f"GC {'/'.join(map(str, n))} (gen 0/1/2), max {longest:6.0f} us"
    tracked = f"  {s.tracked} tracked" if w is not None else ""
    return (
        f"t {s.t_s:6.0f} s  RSS {s.rss_mb:7.1f} MB  {s.cycles:6d} cycles  "
        f"CPU {s.cpu_us_per_cycle:5.0f} us/cycle{wall}  {pauses}{tracked}"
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
    pair(LoopConfig(controller=controller, duration_s=0.3), CycleClock(), False)
    watch = _Stopwatch()
    pair(LoopConfig(controller=controller, duration_s=10.0), watch, False)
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


STEP = 1.25
"""A GC step: the last minute's collections per cycle of a generation over this times the
first minute's (the collector runs on allocation counts: a per-cycle allocation that grew
shows here, whatever the machine's speed)."""
TRACKED_STEP = 1.05
"""... or the objects the collector tracks grown by more than this factor (what a full
collection walks: its pause grows with them)."""


def _minutes(samples: list[Sample]) -> tuple[list[Sample], list[Sample]]:
    """The samples of the first minute and of the last minute."""
    end = samples[-1].t_s if samples else 0.0
    first = [x for x in samples if x.t_s <= MINUTE_S + 1e-6]
    return first, [x for x in samples if x.t_s > end - MINUTE_S + 1e-6]


def _ratio(part: list[Sample], key: str) -> float:
    """The median over the bursts of ``part`` of the run's figure around a burst over the
    burst's."""
    got = [r for x in part for r in x.ratios[key]]
    return statistics.median(got) if got else math.nan


def _ref_p50(part: list[Sample]) -> float:
    got = [x.ref["p50"] for x in part if x.ref is not None and x.ref["n"]]
    return statistics.median(got) if got else math.nan


def _report_reference(sampler: Sampler, reference: Reference) -> None:
    samples = sampler.samples
    first, last = _minutes(samples)
    print(
        f"reference: a fresh pair, {reference.cycles} cycles a burst every "
        f"{reference.every_s:g} s ({reference.bursts} bursts); the run's wall per cycle in "
        f"the {reference.cycles // 2} cycles before a burst and the {reference.cycles // 2} "
        "after it over the burst's:"
    )
    around, refs = cycle_histogram(), cycle_histogram()
    for near, burst in sampler.pooled_last:
        around.merge(near)
        refs.merge(burst)
    pooled = [
        (sampler.pooled_first[0].summary(), sampler.pooled_first[1].summary()),
        (around.summary(), refs.summary()),
    ]
    for key in ("p50", "p99"):
        a, b = _ratio(first, key), _ratio(last, key)
        pa, pb = (run[key] / ref[key] if ref["n"] else math.nan for run, ref in pooled)
        print(
            f"  {key} ratio, the median over the minute's bursts: first minute {a:.3f}, last "
            f"minute {b:.3f} ({_pct(a, b)}); the minute's cycles pooled: {pa:.3f}, {pb:.3f} "
            f"({_pct(pa, pb)}) (target within 10 %)"
        )


def _report_gc(
    pauses: GcPauses, samples: list[Sample], cycles: tuple[int, int], timed: bool
) -> None:
    """By generation: collections per 1000 cycles, pause p50/max, first vs last minute; in
    lock-step also the pause in reference cycles (the machine's speed out) and a verdict."""
    first, last = _minutes(samples)
    scale = (_ref_p50(first), _ref_p50(last)) if timed else (math.nan, math.nan)
    steps = []
    for gen, (h1, h2) in enumerate(zip(pauses.first, pauses.last(), strict=True)):
        g1, g2 = h1.summary(), h2.summary()
        rate = [g["n"] / n * 1000 if n else math.nan for g, n in ((g1, cycles[0]), (g2, cycles[1]))]
        line = (
            f"GC gen {gen}: first minute {g1['n']} ({rate[0]:.2f} per 1000 cycles), p50/max "
            f"{g1['p50']:.0f}/{g1['max']:.0f} us; last minute {g2['n']} ({rate[1]:.2f}), "
            f"{g2['p50']:.0f}/{g2['max']:.0f} us"
        )
        if timed and g1["n"] and g2["n"]:
            n1, n2 = g1["p50"] / scale[0], g2["p50"] / scale[1]
            line += f"; p50 in reference cycles {n1:.2f} -> {n2:.2f} ({_pct(n1, n2)})"
        if g1["n"] >= 3 and rate[1] > STEP * rate[0]:
            steps.append(f"gen {gen} collections per cycle")
        print(line)
    if timed:
        t1 = first[-1].tracked if first else 0
        t2 = samples[-1].tracked if samples else 0
        if t1 and t2 > TRACKED_STEP * t1:
            steps.append("objects tracked")
        print(
            f"objects the collector tracks: {t1} at the end of the first minute, {t2} at the "
            f"end ({_pct(t1, t2)}); frozen {gc.get_freeze_count()}; "
            f"collections during reference bursts (not counted above) {pauses.in_reference}"
        )
    print(
        f"GC step (the last minute's collections per cycle over {STEP:g} x the first's, "
        f"or the tracked objects over {TRACKED_STEP:g} x): "
        + (", ".join(steps) if steps else "none")
        + " (pause times are printed, not judged: on a loaded machine they are the load's)"
    )


def _report_end(extra: dict[str, Any], cycles: int, rate_hz: float) -> None:
    trips = extra.get("monitor_trips") or []
    print(
        f"end: phase {extra.get('phase')} at SYNC cycle {cycles} "
        f"(minute {cycles / rate_hz / 60:.1f} of the run), {len(trips)} monitor trips"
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.soak_bench")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--realtime", action="store_true")
    parser.add_argument("--rate-hz", type=float, default=200.0)
    parser.add_argument("--controller", default="fafs")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the law (repeatable), e.g. Kp=1e6 (pid at 200 Hz: Kp=1e6 Kd=2.25e4)",
    )
    parser.add_argument("--rt-priority", type=int, default=None)
    parser.add_argument("--sample-s", type=float, default=10.0)
    parser.add_argument("--reference-cycles", type=int, default=300)
    parser.add_argument("--reference-every-s", type=float, default=5.0)
    parser.add_argument("--no-reference", action="store_true")
    parser.add_argument("--lengths", default=None, help="e.g. 2,16,40 (s): RSS after each")
    args = parser.parse_args(argv)
    if args.lengths:
        _lengths([float(x) for x in args.lengths.split(",")], args.controller)
        return
    wall_s = args.minutes * 60.0
    reference = None
    law = {k: float(v) for k, _, v in (item.partition("=") for item in args.set)}
    if args.realtime:
        cfg = LoopConfig(
            controller=args.controller,
            controller_config=law,
            rate_hz=args.rate_hz,
            duration_s=wall_s,
        )
        what = f"realtime at {args.rate_hz:g} Hz for {args.minutes:g} min of trajectory"
    else:
        per_cycle = _calibrate(args.controller)
        if not args.no_reference:
            reference = Reference(args.controller, args.reference_cycles, args.reference_every_s)
            # the bursts' share of the wall time: cycles and about 0.3 s of start-up each
            share = (args.reference_cycles * per_cycle + 0.3) / args.reference_every_s
            wall_s /= 1.0 + share
        cycles = wall_s / per_cycle
        cfg = LoopConfig(
            controller=args.controller, controller_config=law, duration_s=cycles * 0.001
        )  # 1 kHz
        what = (
            f"lock-step, {per_cycle * 1e6:.0f} us of wall per cycle (calibrated): "
            f"{cfg.duration_s:.0f} s of trajectory at 1 kHz for about {args.minutes:g} min"
        )
    print(
        f"soak: {args.controller}{f' {law}' if law else ''}, fd-1M-8M, "
        f"run_controller + serve_emulator (thread), {what}",
        flush=True,
    )
    t = time.perf_counter()
    prepare(replace(cfg, duration_s=3600.0))
    print(f"set-up (prepare) of a one-hour run: {(time.perf_counter() - t) * 1e3:.0f} ms")
    gc.collect()
    clock = CycleClock(timed=not args.realtime, reference=reference)
    pauses = GcPauses(args.sample_s, clock)
    watch = Watch() if args.realtime else None
    gc.callbacks.append(pauses)
    sampler = Sampler(clock, pauses, args.sample_s, watch)
    sampler.start()
    t = time.perf_counter()
    try:
        ctl, emu = pair(cfg, clock, args.realtime, args.rt_priority, watch=watch)
    finally:
        sampler.stop()
        gc.callbacks.remove(pauses)
    took = time.perf_counter() - t
    samples = sampler.samples
    points = [(x.t_s, x.rss_mb) for x in samples]
    print(f"\nran {took / 60:.1f} min, {ctl.cycles} SYNC cycles, {len(points)} samples")
    if points:
        print(
            f"RSS {points[0][1]:.1f} MB at the first sample, {points[-1][1]:.1f} MB at "
            f"the last; slope {slope_mb_per_hour(points):+.2f} MB/hour over all samples, "
            f"{slope_mb_per_hour(points, MINUTE_S):+.2f} MB/hour after the first minute "
            "(target < 5)"
        )
    cpu_last = sum(c for c, _ in sampler.cpu_last), sum(n for _, n in sampler.cpu_last)
    cpu_first = sampler.cpu_first
    if cpu_first[1] and cpu_last[1]:
        a, b = cpu_first[0] / cpu_first[1] * 1e6, cpu_last[0] / cpu_last[1] * 1e6
        print(f"CPU per cycle (process): first minute {a:.0f} us, last {b:.0f} us ({_pct(a, b)})")
    if not args.realtime:
        last_wall = cycle_histogram()
        for part in sampler.last:
            last_wall.merge(part)
        print(_compare("wall per cycle", sampler.first.summary(), last_wall.summary()))
        if reference is not None:
            _report_reference(sampler, reference)
    first, last = _minutes(samples)
    cycles = (sum(x.cycles for x in first), sum(x.cycles for x in last))
    _report_gc(pauses, samples, cycles, reference is not None)
    _report_end(ctl.extra, ctl.cycles, args.rate_hz if args.realtime else 1000.0)
    if watch is not None and watch.minutes:
        print(f"realtime verdict, first minute: {watch.minutes[0]}")
        if len(watch.minutes) > 1:
            print(f"realtime verdict, last minute:  {watch.minutes[-1]}")
    if isinstance(emu, BaseException):
        print(f"emulator: {type(emu).__name__}: {emu}")


if __name__ == "__main__":
    main()
