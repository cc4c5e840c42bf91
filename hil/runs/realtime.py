"""Wall-clock loops: the SYNC master's fixed-rate loop, the drives' own clock, and the process
hygiene a fixed-rate loop in CPython needs (shared/reference/realtime-python.md).

**The master** runs on ``time.monotonic()`` with absolute deadlines ``t0 + k T`` (no drift) and
sends the SYNC at the start of each period. It *waits by sleeping* (``clock_nanosleep`` since
Python 3.11, timer slack 1 us): a spin would keep the GIL from the emulator thread of the same
process, which then answers late. A SYNC that comes a period or more late is an overrun: the
loop *skips* the periods already gone (counted; it never bursts to catch up) and sends the next
SYNC at once. As in CiA 301, the SYNC counter counts SYNCs sent, not periods: the skipped
periods move the time base (``t0`` slips by them), the next SYNC carries the next cycle number,
and so the overrun is seen where it is, by the ``sync_overrun`` check and the drives' SYNC
watchdog on their own clock, not as alive-counter jumps of every frame of the cycle (which are
frames lost on the bus). A unit whose feedback or neighbour frames did not arrive in time sends
nothing for that cycle (the drive holds its last command), counted per leg, and the cycle is
closed with the node's deadline hook.

**Slack work.** Once the cycle's commands are out, the time left until the next deadline is
slack: the loop handles what is queued on its bus, hands the cycle's frames to the MCAP writer
process (:class:`hil.logs.record_process.ProcessFrameRecorder`, one non-blocking pipe write) and
runs the young generations of the garbage collector, never closer than ``SLACK_MARGIN_S`` to
the next SYNC.

**Hygiene** (:func:`prepare_process`, each lever optional and measured by
``make bench-realtime``):

* garbage collection: ``gc.freeze()`` after set-up and warm-up, the automatic collector off
  during the loop, ``gc.collect(0)`` / ``gc.collect(1)`` in slack every ``GC_EVERY`` cycles,
  a full collection after the run;
* warm-up before the enable handshake: a short lock-step run of the same configuration on a
  private virtual bus (first calls of every code path, the adaptive interpreter's
  specialisation, the compiled plant kernels of the free and the braked legs), so the first
  cycles of the real run are as fast as the rest;
* ``--rt-priority N``: SCHED_FIFO (threads created afterwards inherit it), ``--cpu LIST``:
  affinity, ``mlockall(MCL_CURRENT | MCL_FUTURE)``; where the OS refuses one, one line says so
  and the run goes on without it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import math
import os
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError
from hil.logs.record_process import ProcessFrameRecorder
from hil.node.controller_node import ControllerNode
from hil.runs.rt_stats import Histogram, LatencyProbe

SLACK_MARGIN_S = 0.00025
"""Slack work stops this long before the next SYNC is due."""
GC_EVERY = 50
"""Cycles between two young-generation collections in slack (one in ten of them: gen 1)."""
TIMER_SLACK_NS = 1000
"""The loop threads' timer slack (Linux default: 50 us), so a sleep ends when asked."""

SYNC_SOURCES = ("auto", "python", "kernel")
"""Who times the SYNC: the master's loop (python), SocketCAN's broadcast manager (kernel),
or the kernel where the bus is SocketCAN and the loop elsewhere (auto)."""

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
"""Linux's PM QoS device: while a process holds it open with a value written, no idle CPU
enters a state whose exit latency exceeds the value (0: idle CPUs poll instead of halting)."""
_qos_fds: list[int] = []  # held open for the life of the process (closing it drops the request)

_PR_SET_TIMERSLACK = 29
_MCL_CURRENT = 1
_MCL_FUTURE = 2


@dataclass(frozen=True)
class RealtimeOptions:
    """Process-level levers of a realtime run (``--rt-priority``, ``--cpu``, ...)."""

    rt_priority: int | None = None  # SCHED_FIFO priority 1..99; None: the default scheduler
    cpus: tuple[int, ...] | None = None  # affinity; None: every CPU
    mlock: bool = False  # mlockall (the CLI's realtime runs: on), where permitted
    gc_control: bool = True  # freeze after set-up, collect only in slack
    warm_up: bool = True  # a short lock-step run before the enable handshake
    integrate_in_slack: bool = True  # emulator: the plant's integration after the commands
    defer_recording: bool = True  # MCAP frames written by a writer process, not as they pass
    sync_source: str = "auto"  # "python", "kernel" (SocketCAN BCM) or "auto" (kernel there)
    switch_interval_s: float | None = None  # the GIL's switch interval; None: Python's 5 ms
    cpu_latency: bool = False  # hold /dev/cpu_dma_latency at 0 (measured worse on this VM: off)

    def __post_init__(self) -> None:
        if self.sync_source not in SYNC_SOURCES:
            raise ConfigError(
                f"--sync: value {self.sync_source!r} is not one of {', '.join(SYNC_SOURCES)}"
            )
        if self.rt_priority is not None:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            if not lo <= self.rt_priority <= hi:
                raise ConfigError(
                    f"--rt-priority: value {self.rt_priority} outside {lo} .. {hi} (SCHED_FIFO)"
                )
        if self.cpus is not None:
            available = sorted(os.sched_getaffinity(0))
            bad = [c for c in self.cpus if c not in available]
            if not self.cpus or bad:
                raise ConfigError(
                    f"--cpu: value {list(self.cpus)} names CPUs this process may not use "
                    f"(available: {available})"
                )


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """'1', '0,1' or '0-1' -> CPU numbers (the ``taskset -c`` syntax)."""
    cpus: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            cpus.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise ConfigError(f"--cpu: value {text!r} is not a CPU list like 1 or 0-1") from None
    if not cpus or any(c < 0 for c in cpus):
        raise ConfigError(f"--cpu: value {text!r} is not a CPU list like 1 or 0-1")
    return tuple(sorted(set(cpus)))


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


def set_timer_slack(ns: int = TIMER_SLACK_NS) -> bool:
    """This thread's timer slack (Linux prctl); False where it is not available."""
    libc = _libc()
    if libc is None or not sys.platform.startswith("linux"):
        return False
    return bool(libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0)


def prepare_process(opts: RealtimeOptions, say: Callable[[str], None]) -> dict[str, Any]:
    """Apply the process-level levers; each refusal is one line through ``say``. Returns what
    was applied (for the run's statistics). Call it before starting other threads: they
    inherit the scheduling policy and the affinity."""
    applied: dict[str, Any] = {"rt_priority": None, "cpus": None, "mlockall": False}
    if opts.cpus is not None:
        try:
            os.sched_setaffinity(0, opts.cpus)
            applied["cpus"] = list(opts.cpus)
        except OSError as exc:
            say(f"--cpu {list(opts.cpus)}: refused by the OS ({exc.strerror}); running unpinned")
    if opts.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.rt_priority))
            applied["rt_priority"] = opts.rt_priority
        except OSError as exc:
            say(
                f"--rt-priority {opts.rt_priority}: SCHED_FIFO refused by the OS "
                f"({exc.strerror}; needs root or CAP_SYS_NICE / an rtprio limit); "
                "running with the default scheduler"
            )
    if opts.mlock:
        libc = _libc()
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            applied["mlockall"] = True
        else:
            err = ctypes.get_errno() if libc is not None else 0
            reason = os.strerror(err) if err else "no libc"
            say(
                f"mlockall: refused by the OS ({reason}; needs root or CAP_IPC_LOCK / a "
                "memlock limit); pages may be swapped out"
            )
    if opts.cpu_latency:
        applied["cpu_latency_us"] = hold_cpu_latency(0, say)
    applied["timer_slack_ns"] = TIMER_SLACK_NS if set_timer_slack() else None
    if opts.switch_interval_s is not None:
        sys.setswitchinterval(opts.switch_interval_s)
    applied["switch_interval_s"] = sys.getswitchinterval()
    return applied


def hold_cpu_latency(us: int, say: Callable[[str], None]) -> int | None:
    """Ask Linux's PM QoS for at most ``us`` microseconds of CPU wake-up latency, for the rest
    of this process's life (what ``cyclictest`` does): with 0 an idle CPU polls rather than
    halts, so a timer or a frame wakes the loop without the exit from a sleep state, which in
    a virtual machine is the hypervisor rescheduling the halted vCPU (measured on this machine:
    README "Wall-clock time"). Returns the value held, or None with one line through ``say``
    where the device is missing or refused."""
    if _qos_fds:
        return us
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError as exc:
        say(
            f"{CPU_DMA_LATENCY} {us}: refused by the OS ({exc.strerror}; needs root and a "
            "Linux kernel with PM QoS); idle CPUs may sleep, and waking them takes longer"
        )
        return None
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        os.close(fd)
        say(
            f"{CPU_DMA_LATENCY} {us}: refused by the OS ({exc.strerror}); idle CPUs may "
            "sleep, and waking them takes longer"
        )
        return None
    _qos_fds.append(fd)
    return us


class GcControl:
    """The collector kept out of the loop: frozen after set-up, collected in slack only."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.was_enabled = gc.isenabled()
        self.collections = [0, 0]  # gen 0, gen 1 collections run in slack
        self.cost = Histogram(bin_us=5.0, max_us=20_000.0)
        self._due = GC_EVERY
        self.frozen = 0

    def start(self) -> None:
        if not self.enabled:
            return
        gc.collect()
        gc.freeze()
        self.frozen = gc.get_freeze_count()
        gc.disable()

    def in_slack(self, cycle: int, until: float) -> None:
        """Collect a young generation if it is due and there is time until ``until``."""
        if not self.enabled or cycle < self._due or time.monotonic() >= until:
            return
        gen = 1 if (cycle // GC_EVERY) % 10 == 0 else 0
        t = time.perf_counter()
        gc.collect(gen)
        self.cost.add((time.perf_counter() - t) * 1e6)
        self.collections[gen] += 1
        self._due = cycle + GC_EVERY

    def stop(self) -> None:
        """The automatic collector back on. The objects frozen at set-up stay frozen (they
        live as long as the process), and there is no full collection here: in a process
        that hosts another participant's thread (the realtime demo) it would hold the GIL for
        tens of milliseconds while that participant still runs."""
        if self.enabled and self.was_enabled:
            gc.enable()

    def summary(self) -> dict[str, Any]:
        return {
            "controlled": self.enabled,
            "frozen_objects": self.frozen,
            "gen0_collections": self.collections[0],
            "gen1_collections": self.collections[1],
            "collect_us": self.cost.summary(),
        }


def wait_until(deadline: float) -> None:
    """Sleep (GIL released) until ``time.monotonic() >= deadline``."""
    while (left := deadline - time.monotonic()) > 0:
        time.sleep(left)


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


def realtime_master(
    node: ControllerNode,
    bus: Any,
    period_s: float,
    *,
    killed_at: int | None = None,
    probe: LatencyProbe | None = None,
    recorder: ProcessFrameRecorder | None = None,
    gc_control: GcControl | None = None,
) -> dict[str, Any]:
    """Fixed-rate loop with absolute deadlines; returns the run's realtime statistics."""
    c = CycleStats(period_s)
    # drift: least squares of SYNC time over cycle number, in running sums
    s_n = 0
    s_k = s_t = s_kk = s_kt = 0.0
    prev: tuple[int, float] | None = None
    first_t: float | None = None
    gcc = gc_control if gc_control is not None else GcControl(False)
    gcc.start()
    set_timer_slack()
    n = node.max_cycles if killed_at is None else min(node.max_cycles, killed_at)
    t0 = time.monotonic() + period_s
    k = 0
    monotonic, perf = time.monotonic, time.perf_counter
    try:
        while k < n and not node.finished:
            deadline = t0 + k * period_s
            wait_until(deadline)
            now = monotonic()
            late_by = now - deadline
            if late_by >= period_s:  # overrun: skip the periods already gone, never burst
                missed = int(late_by // period_s)
                c.overruns += 1
                c.skipped += missed
                node.note_overrun(k, missed)
                t0 += missed * period_s  # the time base slips; the SYNC counter does not
                deadline = t0 + k * period_s
                late_by = now - deadline
            c.lateness.add(late_by * 1e6)
            c.last_late = late_by
            if prev is not None:
                c.interval.add(abs((now - prev[1]) / (k - prev[0]) - period_s) * 1e6)
            prev = (k, now)
            if first_t is None:
                first_t = now
            rel = now - first_t
            s_n += 1
            s_k += k
            s_t += rel
            s_kk += k * k
            s_kt += k * rel
            if probe is not None:
                probe.begin(k, time.time())
            node.send_sync(k)
            busy = 0.0
            next_deadline = deadline + period_s
            while not node.cycle_complete(k):
                left = next_deadline - monotonic()
                if left <= 0:
                    break
                msg = bus.recv(timeout=left)
                if msg is None:
                    break
                t = perf()
                node.handle(msg)
                busy += perf() - t
            if not node.cycle_complete(k):
                c.incomplete += 1
                t = perf()
                node.on_deadline()  # close the cycle with what arrived (as lock-step does)
                busy += perf() - t
            else:
                c.cycle_span.add((monotonic() - now) * 1e6)
                # what is already queued (our own unit frames back: the neighbours' exchange
                # of this cycle, heartbeats) is handled now, in the slack, not after the next
                # SYNC, where it would hold the GIL while the drives answer
                t = perf()
                while (msg := bus.recv(timeout=0)) is not None:
                    node.handle(msg)
                busy += perf() - t
            c.compute.add(busy * 1e6)
            c.compute_minutes.add(busy * 1e6)
            slack_until = next_deadline - SLACK_MARGIN_S
            if recorder is not None:
                recorder.drain(slack_until)
            node.in_slack(slack_until)  # the trajectory's next block, ahead
            gcc.in_slack(k, slack_until)
            k += 1
    finally:
        gcc.stop()
    slope = period_s
    if s_n >= 2:
        den = s_kk - s_k * s_k / s_n
        if den:
            slope = (s_kt - s_k * s_t / s_n) / den
    stats = c.summary(
        node,
        period_s,
        slope,
        source="python (monotonic clock, sleep)",
        policy="skip (an overrun skips the periods already past; no catch-up burst)",
        gc_control=gcc,
        probe=probe,
    )
    if recorder is not None:
        recorder.flush()
    return stats


def uses_kernel_sync(opts: RealtimeOptions, interface: str) -> bool:
    """Whether a master with these options on this python-can interface hands its SYNC to
    the kernel (refused at start where the interface is not SocketCAN)."""
    if opts.sync_source == "kernel" and interface != "socketcan":
        raise ConfigError(
            f"--sync kernel: interface {interface!r} has no broadcast manager; it needs "
            "--interface socketcan (or --sync python)"
        )
    return opts.sync_source == "kernel" or (opts.sync_source == "auto" and interface == "socketcan")


def kernel_sync_master(
    node: ControllerNode,
    bus: Any,
    period_s: float,
    protocol: Any,
    *,
    timeout_s: float,
    killed_at: int | None = None,
    probe: LatencyProbe | None = None,
    recorder: ProcessFrameRecorder | None = None,
    gc_control: GcControl | None = None,
) -> dict[str, Any]:
    """The SYNC from the kernel (:func:`hil.bus.kernel_sync.start_kernel_sync`): SocketCAN's
    broadcast manager sends the precomputed SYNC sequence on its own timer, and the master
    starts each cycle on its SYNC received back from the bus (the cycle number from the CiA 301
    counter, unwrapped). The statistics are those of :func:`realtime_master`, with the SYNC's
    times the kernel's receive time stamps: the interval jitter is the kernel's; the lateness
    is how long after its SYNC the master began the cycle; a cycle begun a period or more late
    is an overrun (counted; the drives had the SYNC on time and wait for the command)."""
    from hil.bus.kernel_sync import start_kernel_sync
    from hil.errors import RunError
    from hil.protocol.sync import CycleUnwrapper

    sync_id = node.sync_frame_id
    decoder = protocol.decoder()
    unwrapper = CycleUnwrapper()
    c = CycleStats(period_s)  # lateness: handling time minus the SYNC's kernel time stamp
    rejected = 0
    prev: tuple[int, float] | None = None
    first: tuple[int, float] | None = None
    gcc = gc_control if gc_control is not None else GcControl(False)
    n = node.max_cycles if killed_at is None else min(node.max_cycles, killed_at)
    monotonic, perf = time.monotonic, time.perf_counter
    k = -1
    busy = 0.0
    began = 0.0
    done = True
    gcc.start()
    set_timer_slack()
    kernel = start_kernel_sync(bus, protocol, node.fd, period_s)
    try:
        heard = monotonic()
        while not node.finished:
            msg = bus.recv(timeout=max(2 * period_s, 0.01))
            now = monotonic()
            if msg is None:
                if now - heard > timeout_s:
                    raise RunError(
                        f"kernel SYNC: no SYNC received back for {timeout_s:g} s on "
                        f"{kernel.where} (is the interface up?)"
                    )
                continue
            if msg.arbitration_id != sync_id:
                t = perf()
                node.handle(msg)
                busy += perf() - t
                if not done and node.cycle_complete(k):
                    done = True
                    c.cycle_span.add((monotonic() - began) * 1e6)
                    if recorder is not None:
                        recorder.drain(math.inf)
                    node.in_slack(began + period_s - SLACK_MARGIN_S)
                    gcc.in_slack(k, began + period_s - SLACK_MARGIN_S)
                continue
            heard = now
            result = decoder.decode(msg)
            if not result.ok:
                rejected += 1
                continue
            sync = unwrapper.update(int(result.values["cycle_counter"]))
            if sync.stale:
                rejected += 1
                continue
            if k >= 0:
                if not node.cycle_complete(k):
                    c.incomplete += 1
                    t = perf()
                    node.on_deadline()
                    busy += perf() - t
                c.compute.add(busy * 1e6)
                c.compute_minutes.add(busy * 1e6)
            k = sync.cycle
            if k >= n:
                break
            stamp = msg.timestamp
            late = time.time() - stamp
            c.last_late = late
            c.lateness.add(late * 1e6)
            if late >= period_s:  # begun a period or more after its SYNC: an overrun
                c.overruns += 1
                node.note_overrun(k, int(late // period_s))
            c.skipped += sync.lost  # SYNCs the kernel sent that this socket never received
            if prev is not None:
                c.interval.add(abs((stamp - prev[1]) / (k - prev[0]) - period_s) * 1e6)
            prev = (k, stamp)
            if first is None:
                first = (k, stamp)
            began = monotonic()
            busy = 0.0
            done = False
            node.begin_cycle(k)
            if probe is not None:
                probe.begin(k, stamp)
    finally:
        kernel.stop()
        gcc.stop()
    slope = period_s
    if first is not None and prev is not None and prev[0] > first[0]:
        slope = (prev[1] - first[1]) / (prev[0] - first[0])
    stats = c.summary(
        node,
        period_s,
        slope,
        source="kernel (SocketCAN broadcast manager, 240 precomputed frames)",
        policy="the kernel keeps the rate; a cycle begun a period late is an overrun",
        gc_control=gcc,
        probe=probe,
    )
    stats["sync_frames_rejected"] = rejected
    if recorder is not None:
        recorder.flush()
    return stats


def serve_realtime(
    node: Any,
    bus: Any,
    period_s: float,
    timeout_s: float,
    *,
    recorder: ProcessFrameRecorder | None = None,
) -> dict[str, Any]:
    """The drives' own clock: a period after the last SYNC (or idle period) without a new
    SYNC, run one idle period. Ends at the NMT stop, or with
    :class:`hil.runs.processes.LockstepTimeoutError` after ``timeout_s`` without a frame.

    Returns the emulator's realtime statistics: compute per SYNC (the node's handling of the
    SYNC: drives, feedback, plant advance) and per frame, idle periods."""
    from hil.runs.processes import LockstepTimeoutError

    set_timer_slack()
    per_sync = Histogram()  # the SYNC's handling: drives, watchdogs, feedback
    per_advance = Histogram()  # the plant's integration over the period
    per_frame = Histogram(bin_us=1.0, max_us=5_000.0)  # a command or other frame
    idle = 0
    due: float | None = None  # when the next SYNC is late (set by the first one)
    advance_by = math.inf  # integrate by then even if a leg's command is missing
    last_frame = time.monotonic()
    monotonic, perf = time.monotonic, time.perf_counter
    while not node.stopped:
        now = monotonic()
        if now - last_frame > timeout_s:
            raise LockstepTimeoutError(f"emulator (realtime): no frame for {timeout_s:g} s")
        if node.advance_due and (now >= advance_by or node.commands_in()):
            t = perf()
            node.advance_pending()
            per_advance.add((perf() - t) * 1e6)
            if recorder is not None:
                recorder.drain(math.inf)  # the period's frames to the writer process
            continue
        wait = period_s if due is None else max(0.0, due - now)
        if node.advance_due:
            wait = min(wait, max(0.0, advance_by - now))
        msg = bus.recv(timeout=wait)
        if msg is not None:
            last_frame = monotonic()
            cycle = node.cycle
            t = perf()
            node.handle(msg)
            spent = (perf() - t) * 1e6
            if node.cycle != cycle:  # a SYNC: the next one is due a period (+ margin) later
                per_sync.add(spent)
                due = monotonic() + 1.5 * period_s
                advance_by = due - 1.1 * period_s
            else:
                per_frame.add(spent)
        elif due is not None and monotonic() >= due:
            node.idle_period()
            idle += 1
            due += period_s
    if recorder is not None:
        recorder.flush()
    return {
        "compute_per_sync_us": per_sync.summary(),
        "compute_per_advance_us": per_advance.summary(),
        "compute_per_frame_us": per_frame.summary(),
        "idle_periods": idle,
    }


def warm_up(cfg: Any, *, duration_s: float = 0.15) -> float:
    """Run the configuration's loop in lock-step for ``duration_s`` on a private virtual bus,
    without recording or faults, then 0.1 s with a drive fault: every code path of both
    participants (NMT, the enable handshake, the law, the safe stop, the braked legs, an EMCY
    and the fault reaction) runs before the real run's first SYNC. Returns the wall time, s."""
    from dataclasses import replace

    from hil.protocol.profiles import load_profile
    from hil.runs.lockstep import BusConfig, run_lockstep

    t = time.perf_counter()
    rate = cfg.rate_hz if cfg.rate_hz is not None else load_profile(cfg.profile).rate_hz
    period = 1.0 / rate  # a rehearsal is at least one control cycle (a run's least)
    quiet = replace(
        cfg,
        duration_s=min(max(duration_s, period), cfg.duration_s),
        bus=BusConfig("virtual", None),
        record_path=None,
        faults=None,
        kill_controller_at_cycle=None,
        frame_loss=0.0,
    )
    # and once with a drive fault: the EMCY, the fault reaction's ramp, the trip
    fault = {"seed": 0, "fault": [{"kind": "drive_fault", "leg": 1, "cycle": 30, "code": "sensor"}]}
    logging.disable(logging.CRITICAL)  # the rehearsal's lifecycle is not the run's
    try:
        run_lockstep(quiet)
        fault_s = min(max(0.1, period), quiet.duration_s)
        run_lockstep(replace(quiet, duration_s=fault_s, faults=fault))
    finally:
        logging.disable(logging.NOTSET)
    return time.perf_counter() - t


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
