"""Participants as separate processes (or threads): the emulator, and controller processes.

Two modes. **Lock-step** (below). **Realtime** (``realtime=True``): the SYNC master's
fixed-rate loop, or the SYNC from the kernel on SocketCAN, and the drives' own clock, with the
process hygiene of :mod:`hil.runs.realtime`; a unit whose feedback or neighbour frames did not
arrive in time sends nothing for that cycle (the drive holds its last command), counted per
leg.

Lock-step across processes: the SYNC master sends SYNC k, waits until it has seen the force
command of every leg for cycle k on the bus (its own come back by loopback), then sends SYNC
k+1. A CAN bus delivers frames in one order to everybody, so every drive has its command of
cycle k before SYNC k+1, and every leg unit its neighbours' exchange: nothing depends on wall
time, and each identifier carries the same payloads as in the in-process run. Wall time only
bounds waiting (``timeout_s``): a participant that hears nothing for that long stops with an
error instead of hanging.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from hil.errors import ConfigError, RunError
from hil.logs.foxglove_live import Endpoint, FoxgloveLive, serve
from hil.logs.foxglove_scene import FoxgloveScene, StepTimes, TrajectoryPose
from hil.logs.leg_signals import LegSignals
from hil.logs.record import FrameRecorder, McapRecorder, record_truth
from hil.logs.record_process import ProcessFrameRecorder, RecordingProcess
from hil.node.controller_node import ControllerNode, CycleHook
from hil.node.transmit import GuardedBus
from hil.protocol.cia402 import State
from hil.runs.lockstep import (
    LoopConfig,
    RunSetup,
    make_controller,
    make_driven_plant,
    make_emulator,
    make_fault_plan,
    prepare,
    run_metadata,
)
from hil.runs.realtime import (
    GcControl,
    RealtimeOptions,
    kernel_sync_master,
    prepare_process,
    realtime_master,
    serve_realtime,
    uses_kernel_sync,
    warm_up,
)
from hil.runs.rt_stats import LatencyProbe, Taps
from plant_emulator.node import TruthHook


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class LockstepTimeoutError(RunError, TimeoutError):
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


Recorder = McapRecorder | RecordingProcess
Tap = FrameRecorder | ProcessFrameRecorder


def open_recorder(
    cfg: LoopConfig,
    setup: RunSetup,
    role: str,
    *,
    in_process: bool = True,
    scene: FoxgloveScene | None = None,
    live: FoxgloveLive | Endpoint | None = None,
    **extra: str,
) -> Recorder | None:
    """The recorder of a participant process (``cfg.record_path``; None: no recording), with
    the same ``run`` metadata as a lock-step run's plus ``role``. ``in_process=False`` (the
    realtime loops): a writer process (:mod:`hil.logs.record_process`). Prints a ready line.

    ``scene``: the 3D channels it records (:mod:`hil.logs.foxglove_scene`; a writer process
    gets it as data, its desired pose from the steps the loop hands over); ``live``: the
    server that serves its channels, or the ``(host, port)`` to start one on, in this process
    or in the writer process. Without ``cfg.record_path`` but with
    ``live``: the same recorder without a file (the channels are served, not kept)."""
    if cfg.record_path is None and live is None:
        return None
    dbc_text = Path(setup.protocol.source).read_text(encoding="utf-8")
    params_source = str(setup.params.source)
    metadata = run_metadata(cfg, setup.profile, params_source, dbc_text, mode=role, **extra)
    recorder: Recorder
    if in_process:
        server, owned = serve(live)
        recorder = McapRecorder(
            cfg.record_path, metadata=metadata, dbc_text=dbc_text, live=server, own_live=owned
        )
        if scene is not None:
            scene.attach(recorder)
    else:
        recorder = RecordingProcess(
            cfg.record_path,
            metadata=metadata,
            dbc_text=dbc_text,
            dbc_path=setup.protocol.source,
            bus_name=cfg.bus.interface,
            scene=None if scene is None else scene.spec(),
            live=_endpoint(live),
        )
    if cfg.record_path is None:
        print("live view only: nothing is recorded (--record FILE.mcap keeps a log)", flush=True)
    else:
        print(f"recording to {cfg.record_path}", flush=True)
    return recorder


def _endpoint(live: FoxgloveLive | Endpoint | None) -> Endpoint | None:
    """Where a writer process serves (it starts its own server: one of this process cannot
    serve what it writes)."""
    if isinstance(live, FoxgloveLive):
        raise ConfigError(
            "live view of a realtime log: give the writer process an endpoint (host, port), "
            "not a server of this process"
        )
    return live


def _tap_for(recorder: Recorder | None, setup: RunSetup, bus_name: str) -> Tap | None:
    if recorder is None:
        return None
    if isinstance(recorder, RecordingProcess):
        return ProcessFrameRecorder(recorder)
    return FrameRecorder(recorder, setup.protocol, bus_name)


def _close(recorder: Recorder | None, tap: Tap | None, stats: ProcessStats) -> None:
    if recorder is None:
        return
    if isinstance(tap, ProcessFrameRecorder):
        tap.flush()  # what the loop had not handed over yet (an error, a signal)
    recorder.close()
    if tap is not None:
        path = None if recorder.path is None else str(recorder.path)
        stats.extra["recording"] = {"path": path, **tap.stats()}


def serve_emulator(
    cfg: LoopConfig,
    *,
    timeout_s: float = 10.0,
    realtime: bool = False,
    options: RealtimeOptions | None = None,
    on_truth: TruthHook | None = None,
    say: Callable[[str], None] = _say,
) -> ProcessStats:
    """The six drives: answer every SYNC until the master's NMT stop.

    ``realtime``: the drives keep their own clock as real drives do: once the first SYNC came,
    every period without one advances the plant itself (``EmulatorNode.idle_period``), so a
    master that dies or stalls trips the drives' SYNC watchdog (fault, brake, EMCY) on time.
    Without it the plant advances only per SYNC (lock-step across processes). ``options``
    (realtime): the process levers of :mod:`hil.runs.realtime` (default: warm-up, GC control,
    mlockall where permitted). ``on_truth``: called with the plant's pose at every SYNC (the
    realtime demo's log).

    With ``cfg.record_path`` every frame the emulator receives and sends is recorded, with the
    plant's ground-truth pose (``/emulator/truth``) and the run metadata; in a realtime run a
    writer process writes them (:mod:`hil.logs.record_process`)."""
    setup = prepare(cfg)
    driven = make_driven_plant(setup, cfg)
    stats = ProcessStats("emulator")
    gcc: GcControl | None = None
    opts = options if options is not None else RealtimeOptions()
    if realtime:
        stats.extra["process"] = prepare_process(opts, say)
        if opts.warm_up:
            stats.extra["warm_up_s"] = round(warm_up(cfg), 3)
        gcc = GcControl(opts.gc_control)
    else:
        spare = make_driven_plant(setup, cfg)  # load the compiled kernel before the first SYNC
        spare.advance(setup.period_s)
    mode = "realtime, drives' own clock" if realtime else "lock-step, SYNC-driven"
    writer_process = realtime and opts.defer_recording
    recorder = open_recorder(
        cfg,
        setup,
        f"emulate ({mode})",
        in_process=not writer_process,
        scene=FoxgloveScene(driven.plant.params),  # the truth it records; no desired pose
    )
    tap = _tap_for(recorder, setup, cfg.bus.interface)
    enabled_at: list[int] = []  # the first SYNC at which every drive was operation enabled
    try:
        user_truth = on_truth
        rec = recorder

        def on_truth(cycle: int, t_s: float, pose: Any, force: Any) -> None:
            if not enabled_at and all(s is State.OPERATION_ENABLED for s in node.drive_states()):
                enabled_at.append(cycle)
            if rec is not None:
                record_truth(rec, t_s, pose)
            if user_truth is not None:
                user_truth(cycle, t_s, pose, force)

        plan = make_fault_plan(setup, cfg)
        node = make_emulator(setup, driven, on_truth=on_truth, faults=plan)
        node.defer_advance = realtime and opts.integrate_in_slack  # see hil.runs.realtime
        with contextlib.ExitStack() as buses:  # the fault plan's wrapper is shut down too
            raw = buses.enter_context(
                cfg.bus.open(
                    fd=setup.profile.fd, can_filters=node.can_filters(), wall_clock=realtime
                )
            )
            inner = raw if plan is None else buses.enter_context(plan.wrap(raw))
            deferred = tap if isinstance(tap, ProcessFrameRecorder) else None
            bus = GuardedBus(inner, "retry", tap=tap)
            node.bus = bus  # type: ignore[assignment]
            if realtime:
                assert gcc is not None
                gcc.start()
                try:
                    stats.extra["realtime"] = serve_realtime(
                        node, bus, setup.period_s, timeout_s, recorder=deferred
                    )
                finally:
                    gcc.stop()
                stats.extra["realtime"]["gc"] = gcc.summary()
            while not node.stopped:
                node.handle(_recv(bus, timeout_s, "emulator waiting for SYNC or commands"))
                stats.frames_handled += 1
    finally:
        _close(recorder, tap, stats)
    stats.cycles = node.cycle + 1
    stats.extra |= {
        "missing_commands": dict(node.missing_commands),
        "rejected": node.rejected.total,
        "rejections": {r.value: c for r, c in node.decoder.rejections.items()},
        "encode_errors": node.encode_errors.total,
        "final_pose": driven.plant.pose.tolist(),
        "drive_states": [s.name for s in node.drive_states()],
        "emcy_sent": [list(e) for e in node.emcy_sent],
        "enabled_cycle": enabled_at[0] if enabled_at else None,
        "transmit": bus.stats(),
    }
    return stats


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
    options: RealtimeOptions | None = None,
    on_command: CycleHook | None = None,
    metadata: Mapping[str, str] | None = None,
    before_close: Callable[[Recorder], None] | None = None,
    say: Callable[[str], None] = _say,
    live: FoxgloveLive | Endpoint | None = None,
) -> ProcessStats:
    """Leg units ``legs`` on their own bus; with ``sync_master`` also the cycle's SYNC.

    ``options`` (realtime): the process levers of :mod:`hil.runs.realtime` (default: warm-up
    before the enable handshake, GC control, mlockall where permitted). ``on_command``: the
    node's per-command hook (the realtime demo's log). ``metadata``: extra ``run`` metadata.
    ``before_close``: writes more to the recording before it is closed (the demo's truth).
    ``live``: serves the recording's channels over Foxglove's WebSocket protocol: a server of
    this process (an in-process recorder), or the ``(host, port)`` to start one on where the
    log is written (this process, or the realtime master's writer process).

    An in-process recording carries the 3D channels (:mod:`hil.logs.foxglove_scene`): this
    process has no truth, so the platform's pose there is the feedback's (forward kinematics of
    the fed-back leg lengths), the desired pose the trajectory's at the controller's step.

    With ``cfg.record_path`` every frame the process receives (its own come back too:
    ``receive_own_messages``) and every frame it sends is recorded, with the run metadata; in
    a realtime master's run a writer process writes them, handed over once per cycle in the
    slack (:mod:`hil.logs.record_process`: none is dropped)."""
    setup = prepare(cfg)
    opts = options if options is not None else RealtimeOptions()
    # the realtime master hands its log to a writer process once per cycle; a follower has no
    # schedule to find slack in, so it writes as frames come
    writer_process = realtime and sync_master and opts.defer_recording
    records = cfg.record_path is not None or live is not None
    in_process = records and not writer_process
    desired = TrajectoryPose(
        setup.workspace, StepTimes(setup.desired.start_s, setup.desired.period_s)
    )
    leg_signals: list[LegSignals] = []  # once the recorder is open
    steps_to: list[ProcessFrameRecorder] = []  # a writer process's tap, once it is open
    user_command = on_command
    last_leg = max(legs)

    def on_command_all(cycle: int, step: int, leg: int, f: float, unit: Any) -> None:
        desired.step = step
        for signals in leg_signals:
            signals.on_command(cycle, step, leg, f, unit)
        if user_command is not None:
            user_command(cycle, step, leg, f, unit)

    def on_command_step(cycle: int, step: int, leg: int, f: float, unit: Any) -> None:
        # a writer process's desired pose: the step, once per cycle, into the frames' stream
        if leg == last_leg:
            for tap in steps_to:
                tap.note_step(step)
        if user_command is not None:
            user_command(cycle, step, leg, f, unit)

    node = make_controller(
        setup,
        cfg,
        legs=legs,
        sync_master=sync_master,
        # recorded in this process: every hook; by a writer process: the step; else the caller's
        on_command=on_command_all if in_process else on_command_step if records else on_command,
    )
    stats = ProcessStats("controller" + (" (SYNC master)" if sync_master else ""))
    if realtime:
        stats.extra["process"] = prepare_process(opts, say)
        if opts.warm_up:
            stats.extra["warm_up_s"] = round(warm_up(cfg), 3)
    mode = "realtime" if realtime else "lock-step"
    recorder = open_recorder(
        cfg,
        setup,
        f"run ({mode}{', SYNC master' if sync_master else ''})",
        in_process=not writer_process,
        scene=FoxgloveScene(setup.params, desired=desired, from_feedback=setup.start_pose),
        live=live,
        legs=repr(list(legs)),
        **dict(metadata or {}),
    )
    if isinstance(recorder, McapRecorder):
        leg_signals.append(LegSignals(recorder, legs=max(legs), clock=time.time))
    tap = _tap_for(recorder, setup, cfg.bus.interface)
    if isinstance(tap, ProcessFrameRecorder):
        steps_to.append(tap)
    try:
        _run_controller_loop(
            cfg, setup, node, stats, tap, legs, sync_master, timeout_s, realtime, opts
        )
    finally:
        if recorder is not None and before_close is not None:
            before_close(recorder)
        _close(recorder, tap, stats)
    return stats


def _run_controller_loop(
    cfg: LoopConfig,
    setup: RunSetup,
    node: ControllerNode,
    stats: ProcessStats,
    tap: Tap | None,
    legs: Sequence[int],
    sync_master: bool,
    timeout_s: float,
    realtime: bool,
    opts: RealtimeOptions,
) -> None:
    kernel_sync = sync_master and realtime and uses_kernel_sync(opts, cfg.bus.interface)
    filters = node.can_filters()
    if kernel_sync:  # the master hears its SYNC back from the kernel's broadcast manager
        filters.append({"can_id": node.sync_frame_id, "can_mask": 0x7FF, "extended": False})
    with cfg.bus.open(
        fd=setup.profile.fd,
        can_filters=filters,
        receive_own_messages=True,
        wall_clock=realtime,
    ) as raw:
        probe = (
            LatencyProbe(setup.protocol, fd=setup.profile.fd, own_legs=legs) if realtime else None
        )
        bus = GuardedBus(raw, "drop" if realtime else "retry", tap=Taps(probe, tap))
        node.bus = bus  # type: ignore[assignment]
        killed = cfg.kill_controller_at_cycle  # tests: the process dies there (no NMT stop)
        if sync_master and realtime:
            _start_network(node, bus, timeout_s)  # type: ignore[arg-type]
            deferred = tap if isinstance(tap, ProcessFrameRecorder) else None
            if deferred is not None:
                deferred.flush()  # the start-up frames, before the first SYNC
            if kernel_sync:
                stats.extra["realtime"] = kernel_sync_master(
                    node,
                    bus,
                    setup.period_s,
                    setup.protocol,
                    timeout_s=timeout_s,
                    killed_at=killed,
                    probe=probe,
                    recorder=deferred,
                    gc_control=GcControl(opts.gc_control),
                    watch=opts.watch,
                )
            else:
                stats.extra["realtime"] = realtime_master(
                    node,
                    bus,
                    setup.period_s,
                    killed_at=killed,
                    probe=probe,
                    recorder=deferred,
                    gc_control=GcControl(opts.gc_control),
                    watch=opts.watch,
                )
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
                node.in_slack(math.inf)  # the trajectory's next block, between cycles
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
            "desired_trajectory": node.desired_rows.stats(),
            "transmit": bus.stats(),
        }
    )


def write_stats(path: str | Path, stats: Sequence[ProcessStats]) -> None:
    Path(path).write_text(json.dumps([vars(s) for s in stats], indent=2, default=str) + "\n")
