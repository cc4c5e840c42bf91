"""Participants as separate processes (or threads): the emulator, and controller processes.

Two modes. **Lock-step** (below). **Realtime** (:func:`run_controller` with ``realtime=True``):
the SYNC master runs a fixed-rate loop on ``time.monotonic()`` with absolute deadlines
``t0 + k T`` (no drift), sending the SYNC at the start of each period; a cycle that overruns
its period is counted and the loop *skips* to the current period (never bursts to catch up);
a unit whose feedback or neighbour frames did not arrive in time sends nothing for that cycle
(the drive holds its last command), counted per leg. The emulator needs no mode: the SYNC is
its clock, and it advances the plant by exactly one period per SYNC in both modes.

Lock-step across processes: the SYNC master sends SYNC k, waits until it has seen the force
command of every leg for cycle k on the bus (its own come back by loopback), then sends SYNC
k+1. A CAN bus delivers frames in one order to everybody, so every drive has its command of
cycle k before SYNC k+1, and every leg unit its neighbours' exchange: nothing depends on wall
time, and each identifier carries the same payloads as in the in-process run. Wall time only
bounds waiting (``timeout_s``): a participant that hears nothing for that long stops with an
error instead of hanging.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from hil.controller_node import ControllerNode
from hil.errors import HilError
from hil.lockstep import (
    LoopConfig,
    RunSetup,
    make_controller,
    make_driven_plant,
    make_emulator,
    make_fault_plan,
    prepare,
    run_metadata,
)
from hil.record import FrameRecorder, McapRecorder, record_truth
from hil.transmit import GuardedBus


class LockstepTimeoutError(HilError, TimeoutError):
    """A lock-step participant heard nothing for its timeout."""


@dataclass
class ProcessStats:
    role: str
    cycles: int = 0
    frames_handled: int = 0
    deadline_cycles: int = 0  # master: cycles closed by the timeout, not by all commands
    send_retries: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def _recv(bus: can.BusABC | GuardedBus, timeout_s: float, what: str) -> can.Message:
    msg = bus.recv(timeout=timeout_s)
    if msg is None:
        raise LockstepTimeoutError(f"{what}: no frame for {timeout_s:g} s")
    return msg


def open_recorder(cfg: LoopConfig, setup: RunSetup, role: str, **extra: str) -> McapRecorder | None:
    """The recorder of a participant process (``cfg.record_path``; None: no recording), with
    the same ``run`` metadata as a lock-step run's plus ``role``. Prints a ready line."""
    if cfg.record_path is None:
        return None
    dbc_text = Path(setup.protocol.source).read_text(encoding="utf-8")
    params_source = str(setup.params.source)
    metadata = run_metadata(cfg, setup.profile, params_source, dbc_text, mode=role, **extra)
    recorder = McapRecorder(cfg.record_path, metadata=metadata, dbc_text=dbc_text)
    print(f"recording to {cfg.record_path}", flush=True)
    return recorder


def _close(recorder: McapRecorder | None, tap: FrameRecorder | None, stats: ProcessStats) -> None:
    if recorder is not None:
        recorder.close()
        if tap is not None:
            stats.extra["recording"] = {"path": str(recorder.path), **tap.stats()}


def serve_emulator(
    cfg: LoopConfig, *, timeout_s: float = 10.0, realtime: bool = False
) -> ProcessStats:
    """The six drives: answer every SYNC until the master's NMT stop.

    ``realtime``: the drives keep their own clock as real drives do: once the first SYNC came,
    every period without one advances the plant itself (``EmulatorNode.idle_period``), so a
    master that dies or stalls trips the drives' SYNC watchdog (fault, brake, EMCY) on time.
    Without it the plant advances only per SYNC (lock-step across processes).

    With ``cfg.record_path`` every frame the emulator receives and sends is recorded, with the
    plant's ground-truth pose (``/emulator/truth``) and the run metadata."""
    setup = prepare(cfg)
    driven = make_driven_plant(setup, cfg)
    warm_up = make_driven_plant(setup, cfg)  # load the compiled kernel before the first SYNC
    warm_up.advance(setup.period_s)
    stats = ProcessStats("emulator")
    recorder = open_recorder(cfg, setup, "emulate (lock-step, SYNC-driven)")
    tap: FrameRecorder | None = None
    try:
        on_truth = None
        if recorder is not None:
            rec = recorder

            def on_truth(cycle: int, t_s: float, pose: Any, _force: Any) -> None:
                record_truth(rec, t_s, pose)

        plan = make_fault_plan(setup, cfg)
        node = make_emulator(setup, driven, on_truth=on_truth, faults=plan)
        with cfg.bus.open(fd=setup.profile.fd, can_filters=node.can_filters()) as raw:
            if recorder is not None:
                tap = FrameRecorder(recorder, setup.protocol, cfg.bus.interface)
            bus = GuardedBus(raw if plan is None else plan.wrap(raw), "retry", tap=tap)
            node.bus = bus  # type: ignore[assignment]
            if realtime:
                _serve_realtime(node, bus, setup.period_s, timeout_s, stats)
            while not node.stopped:
                node.handle(_recv(bus, timeout_s, "emulator waiting for SYNC or commands"))
                stats.frames_handled += 1
    finally:
        _close(recorder, tap, stats)
    stats.cycles = node.cycle + 1
    stats.extra |= {
        "missing_commands": dict(node.missing_commands),
        "rejected": len(node.rejected),
        "rejections": {r.value: c for r, c in node.decoder.rejections.items()},
        "encode_errors": len(node.encode_errors),
        "final_pose": driven.plant.pose.tolist(),
        "drive_states": [s.name for s in node.drive_states()],
        "emcy_sent": [list(e) for e in node.emcy_sent],
        "transmit": bus.stats(),
    }
    return stats


def _serve_realtime(
    node: Any, bus: GuardedBus, period_s: float, timeout_s: float, stats: ProcessStats
) -> None:
    """The drives' own clock: a period after the last SYNC (or idle period) without a new
    SYNC, run one idle period. Ends at the NMT stop or after ``timeout_s`` without a frame."""
    due: float | None = None  # when the next SYNC is late (set by the first one)
    last_frame = time.monotonic()
    while not node.stopped:
        now = time.monotonic()
        if now - last_frame > timeout_s:
            raise LockstepTimeoutError(f"emulator (realtime): no frame for {timeout_s:g} s")
        wait = period_s if due is None else max(0.0, due - now)
        msg = bus.recv(timeout=wait)
        if msg is not None:
            last_frame = time.monotonic()
            cycle = node.cycle
            node.handle(msg)
            stats.frames_handled += 1
            if node.cycle != cycle:  # a SYNC: the next one is due a period (+ margin) later
                due = time.monotonic() + 1.5 * period_s
        elif due is not None and time.monotonic() >= due:
            node.idle_period()
            stats.extra["idle_periods"] = stats.extra.get("idle_periods", 0) + 1
            due += period_s


NMT_REPEAT_S = 0.1
"""The master repeats the NMT start this often until every node has answered."""


def _start_network(node: ControllerNode, bus: can.BusABC, timeout_s: float) -> None:
    give_up = time.monotonic() + timeout_s
    while not node.network_ready():
        if time.monotonic() > give_up:
            raise LockstepTimeoutError(
                f"start-up: no heartbeat from {node.missing_nodes()} within {timeout_s:g} s "
                "of NMT start (is every process running, on the same channel?)"
            )
        node.start_network()
        repeat = time.monotonic() + NMT_REPEAT_S
        while not node.network_ready() and (left := repeat - time.monotonic()) > 0:
            msg = bus.recv(timeout=left)
            if msg is not None:
                node.handle(msg)


def run_controller(
    cfg: LoopConfig,
    *,
    legs: Sequence[int] = (1, 2, 3, 4, 5, 6),
    sync_master: bool = True,
    timeout_s: float = 10.0,
    realtime: bool = False,
) -> ProcessStats:
    """Leg units ``legs`` on their own bus; with ``sync_master`` also the cycle's SYNC.

    With ``cfg.record_path`` every frame the process receives (its own come back too:
    ``receive_own_messages``) and every frame it sends is recorded, with the run metadata."""
    setup = prepare(cfg)
    node = make_controller(setup, cfg, legs=legs, sync_master=sync_master)
    stats = ProcessStats("controller" + (" (SYNC master)" if sync_master else ""))
    mode = "realtime" if realtime else "lock-step"
    recorder = open_recorder(
        cfg, setup, f"run ({mode}{', SYNC master' if sync_master else ''})", legs=repr(list(legs))
    )
    tap = None if recorder is None else FrameRecorder(recorder, setup.protocol, cfg.bus.interface)
    try:
        _run_controller_loop(cfg, setup, node, stats, tap, legs, sync_master, timeout_s, realtime)
    finally:
        _close(recorder, tap, stats)
    return stats


def _run_controller_loop(
    cfg: LoopConfig,
    setup: RunSetup,
    node: ControllerNode,
    stats: ProcessStats,
    tap: FrameRecorder | None,
    legs: Sequence[int],
    sync_master: bool,
    timeout_s: float,
    realtime: bool,
) -> None:
    with cfg.bus.open(
        fd=setup.profile.fd, can_filters=node.can_filters(), receive_own_messages=True
    ) as raw:
        bus = GuardedBus(raw, "drop" if realtime else "retry", tap=tap)
        node.bus = bus  # type: ignore[assignment]
        killed = cfg.kill_controller_at_cycle  # tests: the process dies there (no NMT stop)
        if sync_master and realtime:
            _start_network(node, bus, timeout_s)  # type: ignore[arg-type]
            stats.extra["realtime"] = _realtime_master(node, bus, setup.period_s, killed)  # type: ignore[arg-type]
            if killed is None:
                node.stop_network()
        elif sync_master:
            _start_network(node, bus, timeout_s)  # type: ignore[arg-type]
            k = 0
            while not node.finished and k < node.max_cycles:
                if killed is not None and k >= killed:
                    break
                node.send_sync(k)
                deadline = time.monotonic() + timeout_s
                while not node.cycle_complete(k):
                    remaining = deadline - time.monotonic()
                    msg = bus.recv(timeout=max(remaining, 0.0))
                    if msg is None:
                        node.on_deadline()  # close the cycle with what arrived, counted
                        stats.deadline_cycles += 1
                        break
                    node.handle(msg)
                    stats.frames_handled += 1
                k += 1
            if killed is None:
                node.stop_network()
        else:
            while not node.stopped:
                msg = _recv(bus, timeout_s, f"controller legs {list(legs)} waiting")
                node.handle(msg)
                stats.frames_handled += 1
    stats.cycles = node.cycle + 1
    stats.extra.update(
        {
            "rejections": dict(node.rejections),
            "ports": {leg: vars(p.stats) for leg, p in node.ports.items()},
            "phase": node.phase.value,
            "lifecycle": node.transitions(),
            "monitor_trips": [str(trip) for trip in node.monitor.trips[:200]],
            "active_cycle": node.lifecycle.active_cycle,
            "transmit": bus.stats(),
        }
    )


def _percentiles_us(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    ordered = sorted(values)

    def pick(q: float) -> float:
        return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))] * 1e6

    return {"p50": pick(0.5), "p99": pick(0.99), "max": ordered[-1] * 1e6}


def _realtime_master(
    node: ControllerNode, bus: can.BusABC, period_s: float, killed_at: int | None = None
) -> dict[str, Any]:
    """Fixed-rate loop with absolute deadlines; returns the per-cycle statistics."""
    lateness: list[float] = []  # SYNC send time minus its deadline
    sync_at: list[tuple[int, float]] = []  # (cycle, SYNC send time)
    compute: list[float] = []  # time spent handling frames in a cycle
    overruns = 0
    skipped = 0
    incomplete = 0
    t0 = time.monotonic() + period_s
    k = 0
    n = node.max_cycles if killed_at is None else min(node.max_cycles, killed_at)
    while k < n and not node.finished:
        deadline = t0 + k * period_s
        now = time.monotonic()
        if now < deadline - 0.002:
            time.sleep(deadline - now - 0.001)
        while (now := time.monotonic()) < deadline:
            pass  # spin the last millisecond: sleep's wake-up jitter is larger than that
        late_by = now - deadline
        if late_by >= period_s:  # overrun: skip the periods already gone, never burst
            missed = min(int(late_by // period_s), n - 1 - k)  # the last SYNC is always sent
            overruns += 1
            skipped += missed
            node.note_overrun(k, missed)
            k += missed
            deadline = t0 + k * period_s
            late_by = now - deadline
        lateness.append(late_by)
        sync_at.append((k, now))
        node.send_sync(k)
        busy = 0.0
        next_deadline = deadline + period_s
        while not node.cycle_complete(k):
            left = next_deadline - time.monotonic()
            if left <= 0:
                break
            msg = bus.recv(timeout=left)
            if msg is None:
                break
            t = time.perf_counter()
            node.handle(msg)
            busy += time.perf_counter() - t
        if not node.cycle_complete(k):
            incomplete += 1
            node.on_deadline()  # close the cycle with what arrived (as lock-step does)
        compute.append(busy)
        k += 1
    # drift: the slope of SYNC time over cycle number, against the period (least squares)
    slope = period_s
    if len(sync_at) >= 2:
        ks = [c for c, _ in sync_at]
        ts = [t for _, t in sync_at]
        k_mean = sum(ks) / len(ks)
        t_mean = sum(ts) / len(ts)
        den = sum((c - k_mean) ** 2 for c in ks)
        slope = sum((c - k_mean) * (t - t_mean) for c, t in sync_at) / den if den else period_s
    intervals = [
        (t1 - t0_) / (k1 - k0) - period_s for (k0, t0_), (k1, t1) in itertools.pairwise(sync_at)
    ]
    per_leg = {
        leg: {
            "feedback_missing": p.stats.feedback_missing,
            "cycles_missed": p.stats.cycles_missed,
            "neighbour_stale": p.stats.neighbour_stale,
        }
        for leg, p in node.ports.items()
    }
    return {
        "period_us": period_s * 1e6,
        "cycles_run": len(lateness),
        "sync_lateness_us": _percentiles_us(lateness),
        "compute_us": _percentiles_us(compute),
        "overruns": overruns,
        "cycles_skipped": skipped,
        "deadline_misses": incomplete,
        "period_error_ppm": (slope / period_s - 1.0) * 1e6,
        "interval_jitter_us": _percentiles_us([abs(x) for x in intervals]),
        "last_sync_late_us": lateness[-1] * 1e6 if lateness else math.nan,
        "legs": per_leg,
        "policy": "skip (an overrun skips the periods already past; no catch-up burst)",
    }


def write_stats(path: str | Path, stats: Sequence[ProcessStats]) -> None:
    Path(path).write_text(json.dumps([vars(s) for s in stats], indent=2, default=str) + "\n")
