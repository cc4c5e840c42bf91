"""The process hygiene a fixed-rate loop in CPython needs (shared/reference/realtime-python.md),
for :mod:`hil.runs.realtime`: the options of a realtime run (:class:`RealtimeOptions`), the
levers applied to the process (:func:`prepare_process`), the collector's control
(:class:`GcControl`) and the warm-up (:func:`warm_up`).

**The levers** (:func:`prepare_process`, each lever optional and measured by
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
import os
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from hil.errors import ConfigError
from hil.runs.rt_stats import Histogram

if TYPE_CHECKING:
    from hil.node.controller_node import ControllerNode
    from hil.runs.cycle_stats import CycleStats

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
    # called with the master's CycleStats and node before the first SYNC, so that a caller may
    # read the counters while the run goes on (``make bench-soak --realtime``: per window)
    watch: Callable[[CycleStats, ControllerNode], None] | None = field(default=None, compare=False)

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
