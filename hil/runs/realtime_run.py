"""The closed loop in wall-clock time in one process: the emulator's six drives in their own
thread (:func:`hil.runs.processes.serve_emulator`, the drives' own clock), the controller and SYNC
master in the calling thread (:func:`hil.runs.processes.run_controller`, the fixed-rate loop of
:mod:`hil.runs.realtime`), both on the configured bus (python-can's ``virtual`` by default).

Why threads and not a child process: the cycle is sequential (SYNC -> the drives' feedback ->
the law -> the commands), so a second core buys only the overlap of the plant's integration
with the law, which the emulator already gets by integrating in the period's slack with the
GIL released in the compiled kernel; a child process would need a bus that crosses
processes (python-can's ``virtual`` does not; SocketCAN vcan does: ``hil emulate --realtime``
+ ``hil run --realtime``), and under a load that keeps one core busy the two processes would
share the other core anyway. ``make bench-realtime`` measures this configuration.

The realtime demo's log is the controller's recording (every frame it received and sent, with
wall-clock time stamps) plus the plant's ground truth, written at the end of the run.
"""

from __future__ import annotations

import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hil.errors import ConfigError, RunError
from hil.logs.record import record_truth
from hil.logs.runlog import RunLog
from hil.runs.lockstep import BusConfig, LoopConfig, RunLogger, prepare
from hil.runs.processes import ProcessStats, Recorder, run_controller, serve_emulator
from hil.runs.realtime import RealtimeOptions, prepare_process, warm_up
from hil.runs.rt_stats import Histogram, latency_histograms

EMULATOR_JOIN_S = 30.0


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass
class RealtimeResult:
    config: LoopConfig
    log: RunLog
    stats: dict[str, Any]
    controller: ProcessStats
    emulator: ProcessStats | None

    def histograms(self) -> dict[str, Histogram]:
        """The cycle latency histograms (SYNC -> feedback -> command)."""
        return latency_histograms(self.stats["realtime"]["latency"])


def run_realtime(
    cfg: LoopConfig,
    opts: RealtimeOptions | None = None,
    *,
    timeout_s: float = 10.0,
    emulator: str = "thread",
    say: Callable[[str], None] = _say,
    live: tuple[str, int] | None = None,
) -> RealtimeResult:
    """Run ``cfg`` in wall-clock time (the controller here, the emulator in a child process
    or a thread); the same log and Table 2 inputs as :func:`hil.runs.lockstep.run_lockstep`, plus
    the realtime statistics. ``live``: where the controller's log is served live
    (:func:`hil.runs.processes.run_controller`)."""
    if emulator not in EMULATOR_PLACES:
        raise ConfigError(f"--emulator: value {emulator!r} is not one of {EMULATOR_PLACES}")
    opts = opts if opts is not None else RealtimeOptions()
    if emulator == "process" and cfg.bus.interface == "virtual" and cfg.bus.channel is None:
        return _run_with_child(cfg, opts, timeout_s=timeout_s, say=say, live=live)
    setup = prepare(cfg)
    bus = cfg.bus
    if bus.channel is None:  # both participants on one fresh virtual channel
        bus = replace(bus, channel=f"stewart-hil-rt-{uuid.uuid4().hex[:12]}")
    logger = RunLogger(setup, cfg.log_max_rows)
    # (wall time, pose) for the recording: the SYNCs the run log keeps (every one unless the
    # run is longer than the log's limit, hil.logs.runlog), written at the end
    truth_at: list[tuple[float, np.ndarray]] = []

    def on_truth(cycle: int, t_s: float, pose: np.ndarray, force: np.ndarray) -> None:
        if logger.keeps(cycle):
            logger.on_truth(cycle, t_s, pose, force)
            truth_at.append((time.time(), pose))

    def write_truth(recorder: Recorder) -> None:
        for stamp, pose in truth_at:
            record_truth(recorder, stamp, pose)

    applied = prepare_process(opts, say)  # before the thread: it inherits policy, affinity
    warm_s = warm_up(cfg) if opts.warm_up else 0.0
    inner = replace(opts, rt_priority=None, cpus=None, mlock=False, warm_up=False)  # applied
    emulator_stats: list[ProcessStats] = []
    failure: list[BaseException] = []

    def emulate() -> None:
        try:
            emulator_stats.append(
                serve_emulator(
                    replace(cfg, bus=bus, record_path=None),
                    timeout_s=timeout_s,
                    realtime=True,
                    options=inner,
                    on_truth=on_truth,
                    say=say,
                )
            )
        except BaseException as exc:  # reported by the caller's thread
            failure.append(exc)

    thread = threading.Thread(target=emulate, name="emulator", daemon=True)
    thread.start()
    try:
        controller = run_controller(
            replace(cfg, bus=bus),
            timeout_s=timeout_s,
            realtime=True,
            options=inner,
            on_command=logger.on_command,
            metadata={"composition": "realtime demo: emulator thread + controller"},
            before_close=write_truth,
            say=say,
            live=live,
        )
    finally:
        thread.join(EMULATOR_JOIN_S)
    if failure:
        raise failure[0]
    emu = emulator_stats[0] if emulator_stats else None
    return _result(cfg, setup, logger, controller, emu, applied,
                   warm_s, "emulator thread + controller in one process")  # fmt: skip


def _result(
    cfg: LoopConfig,
    setup: Any,
    logger: RunLogger,
    controller: ProcessStats,
    emu: ProcessStats | None,
    applied: dict[str, Any],
    warm_s: float,
    composition: str,
) -> RealtimeResult:
    active = controller.extra.get("active_cycle")
    plant_params = setup.plant_params if setup.plant_params is not None else setup.params
    log, replica_spread = logger.build(active, plant_params)
    rt = dict(controller.extra.get("realtime", {}))
    stats: dict[str, Any] = {
        "mode": f"realtime (wall clock; {composition})",
        "cycles": len(log.t_s),
        "sync_cycles": controller.cycles,
        "trajectory_cycles": setup.cycles,
        "log_every_cycles": logger.every,
        "active_cycle": active,
        "phase": controller.extra.get("phase"),
        "lifecycle": controller.extra.get("lifecycle"),
        "monitor_trips": controller.extra.get("monitor_trips"),
        "process": applied,
        "warm_up_s": round(warm_s, 3),
        "realtime": rt,
        "emulator_realtime": None if emu is None else emu.extra.get("realtime"),
        "drive_states": None if emu is None else emu.extra.get("drive_states"),
        "emulator_missing_commands": None if emu is None else emu.extra.get("missing_commands"),
        "emcy_sent": None if emu is None else emu.extra.get("emcy_sent"),
        "ports": controller.extra.get("ports"),
        "controller_rejections": controller.extra.get("rejections"),
        "transmit": controller.extra.get("transmit"),
        "recording": controller.extra.get("recording"),
    }
    if replica_spread is not None:
        stats["estimate_replica_spread_rel"] = replica_spread
    return RealtimeResult(cfg, log, stats, controller, emu)


EMULATOR_PLACES = ("process", "thread")


def _emulator_child(
    sock: Any,
    channel: str,
    cfg: LoopConfig,
    opts: RealtimeOptions,
    out: Any,
    timeout_s: float,
    every: int = 1,
) -> None:
    """The emulator's child process: serve the drives on the socket pair, then send back the
    statistics and the plant's pose at every ``every``-th SYNC (the run log's, with its wall
    time)."""
    import signal

    from hil.bus.pair_bus import register

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends the run (NMT stop)
    register(channel, sock)
    truth: list[tuple[int, float, float, list[float]]] = []

    def on_truth(cycle: int, t_s: float, pose: np.ndarray, force: np.ndarray) -> None:
        if cycle % every == 0:
            truth.append((cycle, t_s, time.time(), pose.tolist()))

    try:
        stats = serve_emulator(
            replace(cfg, bus=BusConfig("socketpair", channel), record_path=None),
            timeout_s=timeout_s,
            realtime=True,
            options=opts,
            on_truth=on_truth,
        )
        out.send(("ok", stats, truth))
    except BaseException as exc:  # reported by the parent
        out.send(("error", f"{type(exc).__name__}: {exc}", truth))


def _run_with_child(
    cfg: LoopConfig,
    opts: RealtimeOptions,
    *,
    timeout_s: float,
    say: Callable[[str], None],
    live: tuple[str, int] | None = None,
) -> RealtimeResult:
    """The emulator in a child process (its own interpreter and GIL, on the other core), on a
    socket pair (:mod:`hil.bus.pair_bus`); the controller and SYNC master here."""
    import multiprocessing

    from hil.bus.pair_bus import register, socket_pair

    setup = prepare(cfg)
    logger = RunLogger(setup, cfg.log_max_rows)
    channel = f"stewart-hil-pair-{uuid.uuid4().hex[:12]}"
    ours, theirs = socket_pair()
    register(channel, ours)
    applied = prepare_process(opts, say)  # the child inherits the policy (fork+exec)
    ctx = multiprocessing.get_context("spawn")
    result_in, result_out = ctx.Pipe(duplex=False)
    child_opts = replace(opts, cpus=None, rt_priority=None)  # inherited; warm-up its own
    child = ctx.Process(
        target=_emulator_child,
        args=(theirs, channel, cfg, child_opts, result_out, timeout_s, logger.every),
        name="emulator",
    )
    child.start()
    theirs.close()
    result_out.close()
    warm_s = warm_up(cfg) if opts.warm_up else 0.0
    inner = replace(opts, rt_priority=None, cpus=None, mlock=False, warm_up=False)
    truth_at: list[tuple[float, list[float]]] = []

    def write_truth(recorder: Any) -> None:
        for stamp, pose in truth_at:
            record_truth(recorder, stamp, np.asarray(pose))

    def collect() -> tuple[str, Any, list[Any]]:
        if not result_in.poll(timeout_s + EMULATOR_JOIN_S):
            raise RunError("realtime demo: the emulator process sent no result")
        return result_in.recv()  # type: ignore[no-any-return]

    got: list[tuple[str, Any, list[Any]]] = []

    def before_close(recorder: Any) -> None:
        got.append(collect())  # the emulator has ended at the NMT stop: its truth
        for _cycle, _t, stamp, pose in got[0][2]:
            truth_at.append((stamp, pose))
        write_truth(recorder)

    try:
        controller = run_controller(
            replace(cfg, bus=BusConfig("socketpair", channel)),
            timeout_s=timeout_s + 30.0,  # the child's start-up (imports, warm-up) included
            realtime=True,
            options=inner,
            on_command=logger.on_command,
            metadata={"composition": "realtime demo: emulator child process + controller"},
            before_close=before_close if cfg.record_path is not None else None,
            say=say,
            live=live,
        )
        if not got:
            got.append(collect())
    finally:
        child.join(EMULATOR_JOIN_S)
        if child.is_alive():
            child.kill()
    status, emu, truth = got[0]
    if status != "ok":
        raise RunError(f"realtime demo: the emulator process failed: {emu}")
    for cycle, t_s, _stamp, pose in truth:
        logger.on_truth(cycle, t_s, np.asarray(pose), np.zeros(6))
    return _result(cfg, setup, logger, controller, emu, applied, warm_s,
                   "emulator child process + controller")  # fmt: skip
