"""Lock-step closed loop in one process: controller node, emulator node, recorder tap.

Each participant owns its own python-can ``Bus`` on the configured interface and channel
(python-can's ``virtual`` by default; ``socketcan`` on vcan0 works unchanged). The simulated
clock is the cycle counter: the master sends SYNC k, every node reacts to what it received
until the bus is quiet, the controller's deadline hook runs, and only then SYNC k+1 goes out.
Nothing reads the wall clock, so the frames are bit-identical from run to run.

Two additions for experiments beyond the paper (both off by default):

* ``LoopConfig.plant_overrides``: entries of the parameter file (dotted keys, e.g.
  ``{"platform.mass_kg": 1825.35}``) changed for the *plant only*; the controllers, the
  trajectory and the node keep the configuration's parameter file (an unknown payload, drive
  noise, ...). The overridden file is validated like any parameter file.
* ``LoopConfig.frame_loss``: each cyclic frame is lost on the bus with this probability
  (seeded, deterministic: :class:`FrameDropper`); no participant receives it. SYNC is exempt:
  in lock-step it is the plant's clock (one period per SYNC), so losing it would stop physical
  time, which no rig does. The nodes' own counters (missing feedback, stale neighbours, held
  commands, counter gaps) show the losses; ``stats["frames_dropped"]`` counts them.

The parts, each in its own module (their names are importable from here too):
:mod:`hil.runs.bus_config` (which bus, its order of frames, its losses), :mod:`hil.runs.setup`
(what a run derives from its configuration, the participants built from it) and
:mod:`hil.runs.collect` (the recorder tap, the run log's collector). This module owns the
configuration (:class:`LoopConfig`), the result and the loop itself.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.controllers.base import LegUnit
from hil.errors import RunError
from hil.logs.foxglove_live import serve
from hil.logs.foxglove_scene import FoxgloveScene, TrajectoryPose
from hil.logs.leg_signals import LegSignals
from hil.logs.record import McapRecorder, record_truth
from hil.logs.runlog import RUNLOG_MAX_ROWS, RunLog
from hil.node.trajectory import WorkspaceTrajectory
from hil.protocol.cia402 import State
from hil.protocol.codec import SYNC, SYNC_FD, Protocol
from hil.protocol.profiles import Profile
from hil.runs.bus_config import DELIVERS_IN_SEND
from hil.runs.bus_config import BusConfig as BusConfig
from hil.runs.bus_config import FrameDropper as FrameDropper
from hil.runs.bus_config import OrderedVirtualBus as OrderedVirtualBus
from hil.runs.collect import GAIN_KEYS as GAIN_KEYS
from hil.runs.collect import RecorderTap as RecorderTap
from hil.runs.collect import RunLogger as RunLogger
from hil.runs.run_config import check_loop_config
from hil.runs.setup import RunSetup as RunSetup
from hil.runs.setup import build_trajectory as build_trajectory
from hil.runs.setup import make_controller as make_controller
from hil.runs.setup import make_driven_plant as make_driven_plant
from hil.runs.setup import make_emulator as make_emulator
from hil.runs.setup import make_fault_plan as make_fault_plan
from hil.runs.setup import overridden_params as overridden_params
from hil.runs.setup import prepare as prepare
from plant_emulator.faults import FaultPlan

DEFAULT_PROFILE = "fd-1M-8M"
_BRAKED_STATES = frozenset({State.SWITCH_ON_DISABLED, State.FAULT, State.NOT_READY_TO_SWITCH_ON})
KERNEL_QUIET_S = 0.0005
KERNEL_GIVE_UP_S = 2.0


@dataclass
class LoopConfig:
    controller: str = "fafs"
    controller_config: Mapping[str, object] = field(default_factory=dict)
    profile: str | Path = DEFAULT_PROFILE
    rate_hz: float | None = None  # None: the profile's rate
    duration_s: float = 6.0
    params_path: str | Path | None = None
    blend_s: float = 0.05
    substeps: int = 2
    bus: BusConfig = field(default_factory=BusConfig)
    record_path: Path | None = None
    trajectory: WorkspaceTrajectory | None = None  # None: the paper's, eqs. (30)-(34)
    initial_pose: Sequence[float] | None = None  # None: at rest at the trajectory's start
    plant_overrides: Mapping[str, object] = field(default_factory=dict)  # plant only
    frame_loss: float = 0.0  # probability that a cyclic frame (not SYNC) is lost on the bus
    frame_loss_seed: int = 0
    monitor: Mapping[str, Any] = field(default_factory=dict)  # [monitor] table (hil.node.monitor)
    safe_stop: Mapping[str, Any] = field(default_factory=dict)  # [safe_stop] (hil.node.safe_stop)
    faults: Mapping[str, Any] | None = None  # [faults] table (plant_emulator.faults)
    stop_at_end: bool = True  # end the run with the safe stop (ramp, quick stop, brake)
    kill_controller_at_cycle: int | None = None  # lock-step: the controller process dies here
    dbc_path: Path | None = None  # None: the shipped DBC (any DBC must pass the contract)
    # memory of a long run (hil.logs.runlog): the run log keeps at most this many rows (every
    # cycle up to it, evenly decimated beyond), the recorder tap the first this many payloads
    # of each identifier (the digests cover every frame)
    log_max_rows: int = RUNLOG_MAX_ROWS

    def __post_init__(self) -> None:
        """Refuse a bad configuration here, before anything is created from it: every number
        in its range, every file it names, the tables, the cross-field rules
        (:func:`hil.runs.run_config.check_loop_config`; :func:`prepare` checks again)."""
        check_loop_config(self)


@dataclass
class RunResult:
    config: LoopConfig
    profile: Profile
    log: RunLog
    # per identifier, the payloads in bus order (recorder tap): the first
    # ``config.log_max_rows`` of each (``stats["frames_not_kept"]`` counts the others)
    frames: dict[int, list[bytes]]
    stats: dict[str, Any]
    frame_digests: dict[int, str] = field(default_factory=dict)  # of every frame (the tap's)

    def digest(self) -> dict[int, str]:
        """sha256 of each identifier's payload sequence (for determinism checks)."""
        if self.frame_digests:
            return dict(sorted(self.frame_digests.items()))
        return {
            fid: hashlib.sha256(b"".join(p for p in payloads)).hexdigest()
            for fid, payloads in sorted(self.frames.items())
        }


def run_metadata(
    cfg: LoopConfig,
    profile: Profile,
    params_source: str,
    dbc_text: str,
    *,
    mode: str,
    **extra: str,
) -> dict[str, str]:
    """The ``run`` metadata of a recording (what ``hil replay`` rebuilds the run from)."""
    return {
        "controller": cfg.controller,
        "controller_config": repr(dict(cfg.controller_config)),
        "profile": profile.name,
        "profile_arg": str(cfg.profile),
        "rate_hz": str(profile.rate_hz),
        "duration_s": str(cfg.duration_s),
        "params": params_source,
        "interface": cfg.bus.interface,
        "mode": mode,
        # for `hil replay --against-controller` (hil/logs/replay.py)
        "dbc_sha256": hashlib.sha256(dbc_text.encode("utf-8")).hexdigest(),
        "params_path": "" if cfg.params_path is None else str(cfg.params_path),
        "blend_s": repr(cfg.blend_s),
        "trajectory": "paper" if cfg.trajectory is None else "custom",
        # safety configuration (hil replay rebuilds the same lifecycle from these)
        "monitor": repr(dict(cfg.monitor)),
        "safe_stop": repr(dict(cfg.safe_stop)),
        "faults": repr(cfg.faults),
        "stop_at_end": str(cfg.stop_at_end),
        "dbc_path": "" if cfg.dbc_path is None else str(cfg.dbc_path),
        **extra,
    }


RUN_TABLES = ("monitor", "safe_stop", "faults")


def load_run_config(path: str | Path) -> dict[str, Any]:
    """A run configuration file: TOML with the tables [monitor], [safe_stop], [faults]
    (each optional); anything else is refused, naming it. The tables' values are validated
    here too (names the file, the field, the value and the limit); the rules that need the
    parameter file or the DBC are :class:`LoopConfig`'s."""
    from hil.config_file import read_toml
    from hil.errors import ConfigError
    from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
    from hil.node.safe_stop import load_config
    from hil.schema import validate

    source = Path(path)
    data = read_toml(source, "run config")
    for key, value in data.items():
        if key not in RUN_TABLES:
            raise ConfigError(
                f"run config '{source}': '{key}' is not a known table "
                f"(allowed: {', '.join(RUN_TABLES)})"
            )
        if not isinstance(value, dict):
            raise ConfigError(f"run config '{source}': '{key}' = {value!r} must be a table")
    try:
        validate(data.get("monitor"), MONITOR_SCHEMA, "monitor.")
        load_config(data.get("safe_stop"))
        if data.get("faults"):
            FaultPlan.from_config(data["faults"], period_s=1.0, protocol=Protocol.load())
    except ConfigError as exc:
        raise ConfigError(f"run config '{source}': {exc}") from None
    return data


Injector = Callable[[int], Sequence[can.Message]]
Handler = Callable[[can.Message], None]


def run_lockstep(
    cfg: LoopConfig,
    *,
    progress: Callable[[int], None] | None = None,
    injector: Injector | None = None,
    live: Any = None,
) -> RunResult:
    """Run the closed loop in lock-step for ``cfg.duration_s``; returns the log and the frames.

    ``injector(cycle)`` (tests, fault injection) returns frames that a foreign node sends on
    the bus right after SYNC ``cycle``, from a bus of its own. ``live``: a
    :class:`hil.logs.foxglove_live.FoxgloveLive`, or the ``(host, port)`` to start one on, that
    serves the recording's channels as they are written (needs ``cfg.record_path``).

    The recording carries the platform for Foxglove's 3D panel (:mod:`hil.logs.foxglove_scene`):
    sampled from the truth it records (the plant's pose at each SYNC, the run log's source too),
    the drive states of the feedback frames, and the desired pose at the controller's step.
    """
    setup = prepare(cfg)
    profile, protocol, params = setup.profile, setup.protocol, setup.params
    n = setup.cycles
    driven = make_driven_plant(setup, cfg)
    plant = driven.plant

    logger = RunLogger(setup, cfg.log_max_rows)

    def on_truth(cycle: int, t_s: float, p: np.ndarray, f_applied: np.ndarray) -> None:
        logger.on_truth(cycle, t_s, p, f_applied)
        if recorder is not None:
            record_truth(recorder, t_s, p)
            legs.now_s = t_s

    on_command = logger.on_command

    recorder = None
    if cfg.record_path is not None:
        dbc_text = Path(protocol.source).read_text(encoding="utf-8")
        server, owned = serve(live)  # before the file: a port in use is a usage error
        recorder = McapRecorder(
            cfg.record_path,
            metadata=run_metadata(cfg, profile, params.source, dbc_text, mode="lock-step"),
            dbc_text=dbc_text,
            live=server,
            own_live=owned,
        )
        desired = TrajectoryPose(setup.workspace, setup.desired.times)
        FoxgloveScene(plant.params, desired=desired).attach(recorder)
        legs = LegSignals(recorder)

        def on_command(cycle: int, step: int, leg: int, f: float, unit: LegUnit) -> None:
            logger.on_command(cycle, step, leg, f, unit)
            desired.step = step
            legs.on_command(cycle, step, leg, f, unit)

    buses: list[can.BusABC] = []
    try:
        controller = make_controller(setup, cfg, on_command=on_command)
        faults = make_fault_plan(setup, cfg)
        emulator = make_emulator(setup, driven, on_truth=on_truth, faults=faults)
        # the units' exchange frames reach the co-hosted neighbours through the bus: loopback on
        controller.bus = cfg.bus.open(
            fd=profile.fd, can_filters=controller.can_filters(), receive_own_messages=True
        )
        buses.append(controller.bus)
        emulator.bus = cfg.bus.open(fd=profile.fd, can_filters=emulator.can_filters())
        buses.append(emulator.bus)
        if faults is not None:
            emulator.bus = faults.wrap(emulator.bus)  # shutdown closes the wrapped bus too
            buses[-1] = emulator.bus
        tap = RecorderTap(
            cfg.bus.open(fd=profile.fd),
            protocol,
            recorder,
            cfg.bus.interface,
            keep=cfg.log_max_rows,
        )
        buses.append(tap.bus)
        foreign = cfg.bus.open(fd=profile.fd) if injector is not None else None
        if foreign is not None:
            buses.append(foreign)
        # each participant's receive call and handler (bound once: the drain runs them about
        # forty times a cycle)
        participants: list[tuple[Callable[..., can.Message | None], Handler]] = [
            (controller.bus.recv, controller.handle),
            (emulator.bus.recv, emulator.handle),
            (tap.bus.recv, tap.handle),
        ]
        dropper: FrameDropper | None = None

        def drain() -> bool:
            handled = False
            busy = True
            while busy:
                busy = False
                for recv, handle in participants:
                    msg = recv(0)
                    while msg is not None:
                        busy = handled = True
                        if dropper is None or not dropper.drops(msg):
                            handle(msg)
                        msg = recv(0)
            return handled

        # python-can's virtual bus delivers inside send(): one drain is the whole exchange. A
        # kernel bus (SocketCAN) delivers a moment later, so there the loop also waits until
        # the step is done and the bus has been quiet for KERNEL_QUIET_S (bounded by
        # KERNEL_GIVE_UP_S, after which the deadline hook closes the cycle as usual).
        kernel_bus = cfg.bus.interface not in DELIVERS_IN_SEND

        def settle(done: Callable[[], bool], quiet_s: float = KERNEL_QUIET_S) -> None:
            drain()
            if not kernel_bus:
                return
            give_up = time.monotonic() + KERNEL_GIVE_UP_S
            quiet_since = time.monotonic()
            while time.monotonic() < give_up:
                if drain():
                    quiet_since = time.monotonic()
                elif done() and time.monotonic() - quiet_since >= quiet_s:
                    return
                else:
                    time.sleep(0.0002)

        controller.start_network()
        settle(controller.network_ready)
        if not controller.network_ready():
            raise RunError(f"start-up: no answer to NMT start from {controller.missing_nodes()}")
        if cfg.frame_loss > 0:  # cyclic operation only: the start-up handshake is not lossy
            sync_ids = {protocol.message(name).frame_id for name in (SYNC, SYNC_FD)}
            delays = [getattr(f, "delay_periods", 0) for f in (faults.faults if faults else ())]
            longest_delay = max(delays, default=0)
            dropper = FrameDropper(
                cfg.frame_loss,
                cfg.frame_loss_seed,
                setup.period_s,
                sync_ids,
                horizon=64 + longest_delay,
            )
        killed_at = cfg.kill_controller_at_cycle
        k = 0
        while not controller.finished and k < controller.max_cycles:
            if killed_at is not None and k >= killed_at:
                break
            controller.send_sync(k)
            if foreign is not None and injector is not None:
                for msg in injector(k):
                    foreign.send(msg)
            settle(lambda k=k: controller.cycle_complete(k))  # type: ignore[misc]
            controller.on_deadline()
            drain()
            controller.in_slack(math.inf)  # the trajectory's next block, between cycles
            if progress is not None:
                progress(k)
            k += 1
        if killed_at is not None:
            # the controller process is gone: no SYNC, no commands. The drives' clocks go on
            # (idle_period stands in for their wall clock) until their watchdogs brake them.
            participants[0] = (controller.bus.recv, lambda msg: None)  # nobody reads its socket
            for _ in range(controller.max_cycles - k):
                emulator.idle_period()
                drain()
                if all(s in _BRAKED_STATES for s in emulator.drive_states()):
                    break
        else:
            controller.stop_network()
        settle(lambda: True, quiet_s=0.05)  # the tap's last frames
        sync_cycles = k
        active = controller.lifecycle.active_cycle
        log, replica_spread = logger.build(active, plant.params)
        n_log = len(log.t_s)
        stats: dict[str, Any] = {
            "cycles": n_log,
            "sync_cycles": sync_cycles,
            "trajectory_cycles": n,
            "active_cycle": active,
            "phase": controller.phase.value,
            "lifecycle": controller.transitions(),
            "stop_phases": controller.stop_log,
            "monitor_trips": [str(trip) for trip in controller.monitor.trips[:200]],
            "monitor_counts": dict(controller.monitor.counts),
            "emcy_received": controller.emcy_received[:200],
            "emcy_sent": [list(e) for e in emulator.emcy_sent[:200]],
            "emcy_sent_total": emulator.emcy_sent.total,
            "drive_states": [s.name for s in emulator.drive_states()],
            "controller_killed_at": killed_at,
            "faults": None if faults is None else faults.counters(),
            "fault_log": None if faults is None else faults.log[:200],
            "frames_on_bus": tap.count,
            "frames_recorded": (
                recorder.frames_recorded.get(cfg.bus.interface, 0) if recorder else 0
            ),
            "controller_rejections": dict(controller.rejections),
            "emulator_rejection_reasons": {
                r.value: c for r, c in emulator.decoder.rejections.items()
            },
            "controller_unexpected": controller.unexpected,
            "controller_decoder_rejections": {
                r.value: c for r, c in controller.decoder.rejections.items()
            },
            "emulator_rejections": emulator.rejected.total,
            "emulator_rejections_other": dict(emulator.rejections_other),
            "controller_accepted": controller.decoder.accepted,
            "emulator_accepted": emulator.decoder.accepted,
            "emulator_missing_commands": dict(emulator.missing_commands),
            "ports": {leg: vars(p.stats) for leg, p in controller.ports.items()},
            "drive_saturations": driven.drives.saturated_count.tolist(),
            "lost_frames_controller": controller.decoder.lost_frames,
            "log_every_cycles": logger.every,
            "frames_not_kept": tap.not_kept,
            "desired_trajectory": setup.desired.stats(),
        }
        if dropper is not None:
            stats["frames_dropped"] = sum(dropper.dropped.values())
            stats["frames_dropped_by_message"] = {
                protocol.by_id(fid).name: c  # type: ignore[union-attr]
                for fid, c in sorted(dropper.dropped.items())
            }
        if any(p.desired_all is not None for p in controller.ports.values()):
            stats["ports_others_feedback_missing"] = {
                leg: p.others_missing for leg, p in controller.ports.items()
            }
        if replica_spread is not None:
            stats["estimate_replica_spread_rel"] = replica_spread  # relative, max over params
        return RunResult(cfg, profile, log, tap.frames, stats, tap.digests())
    finally:
        for bus in buses:
            bus.shutdown()
        if recorder is not None:
            recorder.close()
