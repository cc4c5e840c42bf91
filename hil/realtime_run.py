"""The closed loop in wall-clock time in one process: the emulator's six drives in their own
thread (:func:`hil.processes.serve_emulator`, the drives' own clock), the controller and SYNC
master in the calling thread (:func:`hil.processes.run_controller`, the fixed-rate loop of
:mod:`hil.realtime`), both on the configured bus (python-can's ``virtual`` by default).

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

from hil.lockstep import BusConfig, LoopConfig, RunLogger, prepare
from hil.processes import ProcessStats, run_controller, serve_emulator
from hil.realtime import RealtimeOptions, prepare_process, warm_up
from hil.record import McapRecorder, record_truth
from hil.rt_stats import Histogram, latency_histograms
from hil.runlog import RunLog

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
    say: Callable[[str], None] = _say,
) -> RealtimeResult:
    """Run ``cfg`` in wall-clock time (controller here, emulator in a thread); the same log
    and Table 2 inputs as :func:`hil.lockstep.run_lockstep`, plus the realtime statistics."""
    opts = opts if opts is not None else RealtimeOptions()
    setup = prepare(cfg)
    bus = cfg.bus
    if bus.channel is None:  # both participants on one fresh virtual channel
        bus = BusConfig(bus.interface, f"stewart-hil-rt-{uuid.uuid4().hex[:12]}")
    logger = RunLogger(setup)
    truth_at: list[tuple[float, np.ndarray]] = []  # (wall time, pose) for the recording

    def on_truth(cycle: int, t_s: float, pose: np.ndarray, force: np.ndarray) -> None:
        logger.on_truth(cycle, t_s, pose, force)
        truth_at.append((time.time(), pose))

    def write_truth(recorder: McapRecorder) -> None:
        for stamp, pose in truth_at:
            record_truth(recorder, stamp, pose)

    applied = prepare_process(opts, say)  # before the thread: it inherits policy, affinity
    warm_s = warm_up(cfg) if opts.warm_up else 0.0
    inner = replace(opts, rt_priority=None, cpus=None, mlock=False, warm_up=False)  # applied
    emulator: list[ProcessStats] = []
    failure: list[BaseException] = []

    def emulate() -> None:
        try:
            emulator.append(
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
        )
    finally:
        thread.join(EMULATOR_JOIN_S)
    if failure:
        raise failure[0]
    emu = emulator[0] if emulator else None
    active = controller.extra.get("active_cycle")
    plant_params = setup.plant_params if setup.plant_params is not None else setup.params
    log, replica_spread = logger.build(active, plant_params)
    rt = dict(controller.extra.get("realtime", {}))
    stats: dict[str, Any] = {
        "mode": "realtime (wall clock; emulator thread + controller in one process)",
        "cycles": len(log.t_s),
        "sync_cycles": controller.cycles,
        "trajectory_cycles": setup.cycles,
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
