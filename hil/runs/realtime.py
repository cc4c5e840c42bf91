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

The process hygiene (garbage collection, warm-up, SCHED_FIFO, affinity, mlockall) is in
:mod:`hil.runs.rt_process`, the per-cycle statistics in :mod:`hil.runs.cycle_stats`; their
names are importable from here as before.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from hil.errors import ConfigError
from hil.logs.record_process import ProcessFrameRecorder
from hil.node.controller_node import ControllerNode
from hil.runs.cycle_stats import CycleStats, MinuteWindows, realtime_summary
from hil.runs.rt_process import (
    CPU_DMA_LATENCY,
    GC_EVERY,
    SYNC_SOURCES,
    TIMER_SLACK_NS,
    GcControl,
    RealtimeOptions,
    hold_cpu_latency,
    parse_cpu_list,
    prepare_process,
    set_timer_slack,
    warm_up,
)
from hil.runs.rt_stats import Histogram, LatencyProbe

__all__ = [
    "CPU_DMA_LATENCY",
    "GC_EVERY",
    "SLACK_MARGIN_S",
    "SYNC_SOURCES",
    "TIMER_SLACK_NS",
    "CycleStats",
    "GcControl",
    "MinuteWindows",
    "RealtimeOptions",
    "hold_cpu_latency",
    "kernel_sync_master",
    "parse_cpu_list",
    "prepare_process",
    "realtime_master",
    "realtime_summary",
    "serve_realtime",
    "set_timer_slack",
    "uses_kernel_sync",
    "wait_until",
    "warm_up",
]

SLACK_MARGIN_S = 0.00025
"""Slack work stops this long before the next SYNC is due."""


def wait_until(deadline: float) -> None:
    """Sleep (GIL released) until ``time.monotonic() >= deadline``."""
    while (left := deadline - time.monotonic()) > 0:
        time.sleep(left)


def realtime_master(
    node: ControllerNode,
    bus: Any,
    period_s: float,
    *,
    killed_at: int | None = None,
    probe: LatencyProbe | None = None,
    recorder: ProcessFrameRecorder | None = None,
    gc_control: GcControl | None = None,
    watch: Callable[[CycleStats, ControllerNode], None] | None = None,
) -> dict[str, Any]:
    """Fixed-rate loop with absolute deadlines; returns the run's realtime statistics."""
    c = CycleStats(period_s)
    if watch is not None:
        watch(c, node)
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
    watch: Callable[[CycleStats, ControllerNode], None] | None = None,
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
    if watch is not None:
        watch(c, node)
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
