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
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import math
import os
import queue
import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from hil.bus.config import BusOptions
from hil.bus.opener import open_python_can, where
from hil.controllers.base import (
    MODEL_PARAMS_KEY,
    LegUnit,
    is_model_based,
    make_leg_units,
)
from hil.controllers.regressor import ESTIMATE_KEYS, PARAMETER_LABELS, true_parameters
from hil.errors import ConfigError, HilError, RunError
from hil.logs.foxglove_live import serve
from hil.logs.foxglove_scene import FoxgloveScene, TrajectoryPose
from hil.logs.leg_signals import LegSignals
from hil.logs.record import McapRecorder, record_truth
from hil.logs.runlog import RUNLOG_MAX_ROWS, RunLog, log_every
from hil.node.controller_node import ControllerNode, CycleHook
from hil.node.joint_trajectory import JointTrajectory
from hil.node.joint_window import JointWindow
from hil.node.trajectory import WorkspaceTrajectory, paper_trajectory
from hil.platform.errors import ParameterError
from hil.platform.kinematics import Kinematics
from hil.platform.params import (
    PlatformParams,
    default_params_path,
    params_from_dict,
    read_params_file,
)
from hil.protocol.cia402 import State
from hil.protocol.codec import SYNC, SYNC_FD, Decoded, Protocol
from hil.protocol.profiles import Profile
from hil.protocol.schedule import heartbeat_due
from hil.runs.run_config import check_loop_config
from plant_emulator.drive import DrivenPlant
from plant_emulator.faults import FaultPlan
from plant_emulator.node import EmulatorNode, TruthHook
from plant_emulator.plant import Plant

DEFAULT_PROFILE = "fd-1M-8M"
_BRAKED_STATES = frozenset({State.SWITCH_ON_DISABLED, State.FAULT, State.NOT_READY_TO_SWITCH_ON})
KERNEL_QUIET_S = 0.0005
KERNEL_GIVE_UP_S = 2.0
GAIN_KEYS = ("K_r_hat", "D_M_hat", "D_C_hat", "D_G_hat")
_channel_ids = itertools.count()


class OrderedVirtualBus(VirtualBus):
    """python-can's virtual bus with one global order of frames, as a real bus has.

    ``VirtualBus.send`` copies a frame into each receiver's queue one after another; two
    threads sending at the same time (the participants of the threaded multi-process tests)
    can interleave there, so that two receivers see the same two frames in different orders
    -- which no CAN bus does. Sending under one lock per process restores a single order."""

    _send_lock = threading.Lock()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """:meth:`VirtualBus.send` with a shallow copy of the frame (and of its payload)
        for each receiver instead of a ``deepcopy``: the same frame for a fifth of the cost
        (about 2 us instead of 11), which a 1 kHz loop pays some twenty times per cycle."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        full = False
        with OrderedVirtualBus._send_lock:
            for bus_queue in self.channel:
                own = bus_queue is self.queue
                if own and not self.receive_own_messages:
                    continue
                msg_copy = copy.copy(msg)
                msg_copy.data = bytearray(msg.data)
                msg_copy.timestamp = timestamp
                msg_copy.channel = self.channel_id
                msg_copy.is_rx = not own
                try:
                    bus_queue.put(msg_copy, block=True, timeout=timeout)
                except queue.Full:
                    full = True
        if full:
            raise can.CanOperationError("Could not send message to one or more recipients")


@dataclass(frozen=True)
class BusConfig:
    """python-can's own conventions: ``interface`` and ``channel`` (None: a fresh virtual one),
    and the rest of python-can's options (:class:`hil.bus.config.BusOptions`, resolved from the
    command line and python-can's configuration by :func:`hil.bus.config.resolve_bus`).

    :meth:`open` is where every command opens every bus: the in-process ones here, any other
    through :func:`hil.bus.opener.open_python_can` (checked first, each failure one line)."""

    interface: str = "virtual"
    channel: str | int | None = None
    options: BusOptions = field(default_factory=BusOptions)

    def open(
        self,
        *,
        fd: bool,
        can_filters: list[dict[str, Any]] | None = None,
        receive_own_messages: bool = False,
        wall_clock: bool = False,
    ) -> can.BusABC:
        """Open one participant's bus. ``wall_clock`` (realtime runs): python-can's virtual
        bus stamps each frame with the wall time it was sent, as a kernel stamps received
        frames; otherwise it keeps the simulated time stamps the nodes set (lock-step)."""
        channel = self.channel
        in_process = self.interface in ("virtual", "socketpair")
        if channel is None and not in_process:
            raise ConfigError(
                f"{where(self.interface, channel)}: needs a channel (--channel, e.g. vcan0 or "
                "can0 for socketcan)"
            )
        if channel is None:
            channel = f"stewart-hil-{os.getpid()}-{next(_channel_ids)}"
            object.__setattr__(self, "channel", channel)
        kwargs: dict[str, Any] = {
            "fd": fd or bool(self.options.fd),
            "receive_own_messages": receive_own_messages,
        }
        if self.interface == "virtual":
            kwargs["preserve_timestamps"] = not wall_clock  # simulated: deterministic logs
            # python-can filters a virtual bus in software, inside recv(): a frame that does
            # not match makes recv(timeout=0) return None although more frames wait, which
            # would end a lock-step drain early. Filters only save wake-ups where a kernel
            # applies them (SocketCAN); here every node checks identifiers itself anyway.
            can_filters = None
        if self.interface == "virtual":
            kwargs = {**self.options.as_kwargs(), **kwargs}
            return OrderedVirtualBus(channel=channel, can_filters=can_filters, **kwargs)
        if self.interface == "socketpair":  # the realtime demo's emulator child process
            from hil.bus.pair_bus import PairBus

            return PairBus(str(channel), can_filters=can_filters, **kwargs)
        # every other interface: checked before and translated on failure (hil.bus.opener);
        # python-can's configuration was resolved into the options already
        kwargs = {**self.options.as_kwargs(), **kwargs, "ignore_config": True}
        return open_python_can(self.interface, channel, can_filters=can_filters, **kwargs)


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


class RecorderTap:
    """A passive participant with its own bus: sees every frame, records raw and decoded.

    It keeps the first ``keep`` payloads of each identifier (``frames``) and the sha256 of
    every payload sequence (:meth:`digests`): hashed at the end while every payload is kept,
    and from the first one past ``keep`` on as they come (so a run of hours holds ``keep``
    payloads per identifier, and its digests are exact)."""

    def __init__(
        self,
        bus: can.BusABC,
        protocol: Protocol,
        recorder: McapRecorder | None,
        bus_name: str,
        *,
        keep: int = RUNLOG_MAX_ROWS,
    ) -> None:
        self.bus = bus
        self.decoder = protocol.decoder()
        self.recorder = recorder
        self.bus_name = bus_name
        self.frames: dict[int, list[bytes]] = {}
        self.keep = keep
        self.not_kept = 0
        self._overflow: dict[int, Any] = {}  # identifier -> sha256 of its payloads so far
        self.count = 0
        self._units = {lay.name: {s.name: s.unit for s in lay.signals} for lay in protocol.messages}

    def digests(self) -> dict[int, str]:
        """sha256 of each identifier's payload sequence, every frame included."""
        out = {}
        for fid, payloads in self.frames.items():
            running = self._overflow.get(fid)
            out[fid] = (
                running.copy().hexdigest()
                if running is not None
                else hashlib.sha256(b"".join(payloads)).hexdigest()
            )
        return out

    def handle(self, msg: can.Message) -> None:
        self.count += 1
        data = bytes(msg.data)
        kept = self.frames.get(msg.arbitration_id)
        if kept is None:
            kept = self.frames[msg.arbitration_id] = []
        if len(kept) < self.keep:
            kept.append(data)
        else:
            running = self._overflow.get(msg.arbitration_id)
            if running is None:  # the kept ones first, then every later payload as it comes
                running = self._overflow[msg.arbitration_id] = hashlib.sha256(b"".join(kept))
            running.update(data)
            self.not_kept += 1
        if self.recorder is None:
            return
        self.recorder.record_frame(self.bus_name, msg)
        result = self.decoder.decode(msg)
        if isinstance(result, Decoded):
            self.recorder.record_signals(
                f"/can/{self.bus_name}/{result.name}",
                msg.timestamp,
                {k: float(v) for k, v in result.values.items()},
                self._units.get(result.name),
            )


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


def build_trajectory(cfg: LoopConfig) -> WorkspaceTrajectory:
    return cfg.trajectory if cfg.trajectory is not None else paper_trajectory(blend_s=cfg.blend_s)


@dataclass(frozen=True)
class RunSetup:
    """Everything a participant derives from the configuration, identically in every process."""

    profile: Profile
    protocol: Protocol
    params: PlatformParams
    workspace: WorkspaceTrajectory
    desired: JointWindow  # the joint trajectory by step, evaluated in blocks (bounded memory)
    start_pose: np.ndarray
    plant_params: PlatformParams | None = None  # None: the plant is ``params`` too

    @property
    def period_s(self) -> float:
        return self.profile.period_s

    @property
    def cycles(self) -> int:
        return len(self.desired)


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


def overridden_params(path: str | Path | None, overrides: Mapping[str, object]) -> PlatformParams:
    """The parameter file at ``path`` (None: the shipped one) with dotted-key ``overrides``,
    validated like any parameter file; a key that is not in the file is refused."""
    source = Path(path) if path is not None else default_params_path()
    data = read_params_file(source)
    for key, value in overrides.items():
        *tables, leaf = key.split(".")
        node: Any = data
        for name in tables:
            node = node.get(name) if isinstance(node, dict) else None
        if not isinstance(node, dict) or leaf not in node:
            raise ParameterError(f"plant override '{key}': value {value!r} names no parameter")
        node[leaf] = value
    label = ", ".join(f"{k}={v}" for k, v in overrides.items())
    return params_from_dict(data, source=f"{source} with plant overrides {label}")


def prepare(cfg: LoopConfig) -> RunSetup:
    """Validate the configuration (bus budget included) and derive the run's fixed data."""
    checked = check_loop_config(cfg)
    profile, protocol, params = checked.profile, checked.protocol, checked.params
    workspace = build_trajectory(cfg)
    kinematics = Kinematics(params.base_joints_m, params.top_joints_m)
    joint = JointTrajectory(workspace, kinematics)
    steps = joint.step_count(profile.period_s, workspace.start_s + cfg.duration_s)
    desired = JointWindow(joint, profile.period_s, steps)
    desired.check_stroke((params.stroke_min_m, params.stroke_max_m))
    if isinstance(cfg.log_max_rows, bool) or not isinstance(cfg.log_max_rows, int):
        raise HilError(f"log_max_rows: value {cfg.log_max_rows!r} must be an integer >= 1")
    if cfg.log_max_rows < 1:
        raise HilError(f"log_max_rows: value {cfg.log_max_rows!r} is below the limit 1")
    start = workspace.sample(workspace.start_s)[0] if cfg.initial_pose is None else cfg.initial_pose
    plant_params = checked.plant_params
    return RunSetup(
        profile,
        protocol,
        params,
        workspace,
        desired,
        np.asarray(start, dtype=float),
        plant_params,
    )


def make_driven_plant(setup: RunSetup, cfg: LoopConfig) -> DrivenPlant:
    params = setup.plant_params if setup.plant_params is not None else setup.params
    plant = Plant(params, substeps=cfg.substeps)
    plant.set_state(setup.start_pose)
    return DrivenPlant(plant)


def make_fault_plan(setup: RunSetup, cfg: LoopConfig) -> FaultPlan | None:
    """The run's [faults] table as a seeded plan (None: no faults configured)."""
    if not cfg.faults:
        return None
    return FaultPlan.from_config(cfg.faults, period_s=setup.period_s, protocol=setup.protocol)


def make_emulator(
    setup: RunSetup,
    driven: DrivenPlant,
    *,
    on_truth: TruthHook | None = None,
    faults: FaultPlan | None = None,
) -> EmulatorNode:
    """The six drives (the caller attaches the bus, wrapped by ``faults.wrap`` if any)."""
    profile = setup.profile
    return EmulatorNode(
        driven,
        None,  # type: ignore[arg-type]
        setup.protocol,
        fd=profile.fd,
        period_s=setup.period_s,
        on_truth=on_truth,
        heartbeat_due=lambda leg, cycle: heartbeat_due(profile, leg, cycle),
        feedback_filter=None if faults is None else faults.feedback_filter,
        on_cycle=None if faults is None else faults.on_cycle,
    )


def make_controller(
    setup: RunSetup,
    cfg: LoopConfig,
    *,
    legs: Sequence[int] = (1, 2, 3, 4, 5, 6),
    sync_master: bool = True,
    on_command: CycleHook | None = None,
) -> ControllerNode:
    """The leg units ``legs`` of controller ``cfg.controller`` (the caller attaches the bus)."""
    config = dict(cfg.controller_config)
    if is_model_based(cfg.controller) and cfg.params_path is not None:
        config.setdefault(MODEL_PARAMS_KEY, str(cfg.params_path))  # the controller's model
    units = make_leg_units(cfg.controller, config, period_s=setup.period_s)
    params = setup.params
    return ControllerNode(
        {leg: units[leg - 1] for leg in legs},
        setup.desired,
        None,  # type: ignore[arg-type]
        setup.protocol,
        fd=setup.profile.fd,
        period_s=setup.period_s,
        force_limit_n=params.drive.force_limit_n,
        sync_master=sync_master,
        on_command=on_command,
        stroke_m=(params.stroke_min_m, params.stroke_max_m),
        monitor=cfg.monitor,
        safe_stop=cfg.safe_stop,
        stop_at_end=cfg.stop_at_end,
    )


Injector = Callable[[int], Sequence[can.Message]]


class FrameDropper:
    """Seeded, deterministic frame loss: frame (cycle, identifier) is lost with ``rate``.

    The decision for a frame is drawn once, when a receiver first sees it, and then holds for
    every receiver (the frame is lost on the bus, not by one node). Lock-step delivers frames in
    a fixed order, so the same seed loses the same frames on every run. The cycle of a frame is
    its simulated time stamp over the period (every node stamps its frames so).
    """

    def __init__(
        self, rate: float, seed: int, period_s: float, exempt: set[int], *, horizon: int = 64
    ) -> None:
        self.rate = rate
        self.period_s = period_s
        self.exempt = frozenset(exempt)
        self._rng = random.Random(seed)
        self._decided: dict[tuple[int, int], bool] = {}
        self.dropped: Counter[int] = Counter()
        # decisions older than ``horizon`` cycles are forgotten (bounded memory): no receiver
        # sees a frame that late (the caller adds the longest delay a fault plan holds one)
        self.horizon = horizon
        self._pruned_at = 0

    def drops(self, msg: can.Message) -> bool:
        fid = msg.arbitration_id
        if fid in self.exempt:
            return False
        cycle = round(msg.timestamp / self.period_s)
        key = (cycle, fid)
        lost = self._decided.get(key)
        if lost is None:
            lost = self._decided[key] = self._rng.random() < self.rate
            if lost:
                self.dropped[fid] += 1
            if cycle - self._pruned_at > self.horizon:
                self._prune(cycle - self.horizon)
        return lost

    @property
    def decisions_kept(self) -> int:
        """Frames whose decision is still held (at most about ``horizon`` cycles' worth)."""
        return len(self._decided)

    def _prune(self, oldest: int) -> None:
        self._decided = {k: v for k, v in self._decided.items() if k[0] >= oldest}
        self._pruned_at = oldest + self.horizon


class RunLogger:
    """What the demo's figures and Table 2 read, collected from the participants' hooks: the
    plant's pose at every SYNC (``on_truth``, emulator side) and, per trajectory step, each
    leg's force, coupling, adaptive gains and estimates (``on_command``, controller side).

    Bounded (:mod:`hil.logs.runlog`): a run of more than ``max_rows`` trajectory steps keeps every
    ``every``-th cycle only (cycles that are multiples of ``every``, on both sides, so a row's
    pose and force are of the same cycle); the arrays are sized for at most ``max_rows`` rows."""

    def __init__(self, setup: RunSetup, max_rows: int = RUNLOG_MAX_ROWS) -> None:
        self.setup = setup
        n = setup.cycles
        self.every = every = log_every(n, max_rows)
        rows = -(-n // every)
        self.truth: list[np.ndarray] = []  # pose at every kept SYNC (handshake, stop included)
        self.force = np.zeros((rows, 6))
        self.coupling = np.ones((rows, 6))
        self.gains = {k: np.zeros((rows, 6)) for k in GAIN_KEYS}
        self.estimates = np.full((rows, 6, len(ESTIMATE_KEYS)), np.nan)  # per leg unit (A-S)

    def keeps(self, cycle: int) -> bool:
        """Whether the log keeps SYNC cycle ``cycle``."""
        return cycle % self.every == 0

    def on_truth(self, cycle: int, t_s: float, p: np.ndarray, f_applied: np.ndarray) -> None:
        every = self.every
        if cycle % every:
            return
        index = cycle // every
        truth = self.truth
        while len(truth) <= index:
            truth.append(p)

    def on_command(self, cycle: int, step: int, leg: int, f: float, unit: LegUnit) -> None:
        every = self.every
        if every == 1:
            row = step
        elif cycle % every:
            return
        else:  # the kept cycles from the activation (cycle - step) on, one row each
            row = cycle // every + (cycle - step) // -every  # cycle/every - ceil(active/every)
        if row < len(self.force):
            self.force[row, leg - 1] = f
            state = unit.state()
            self.coupling[row, leg - 1] = state.get("c", 1.0)
            for key in GAIN_KEYS:
                if key in state:
                    self.gains[key][row, leg - 1] = state[key]
            if ESTIMATE_KEYS[0] in state:
                self.estimates[row, leg - 1] = [state[key] for key in ESTIMATE_KEYS]

    def build(
        self, active: int | None, plant_params: PlatformParams
    ) -> tuple[RunLog, dict[str, float] | None]:
        """The run's log from the activation cycle on, and (A-S) the replicas' spread."""
        setup = self.setup
        window, workspace = setup.desired, setup.workspace
        n = setup.cycles
        truth = self.truth
        every = self.every
        first = 0 if active is None else -(active // -every)  # index of the first kept cycle
        offset = 0 if active is None else first * every - active  # its trajectory step
        n_log = 0 if active is None else max(0, min(-((offset - n) // every), len(truth) - first))
        steps = offset + every * np.arange(n_log)
        pose = np.array(truth[first : first + n_log]).reshape(-1, 6)
        table_times = window.times(steps)
        kinematics = Kinematics(plant_params.base_joints_m, plant_params.top_joints_m)
        q = np.array([kinematics.inverse(p) for p in pose]).reshape(-1, 6)
        pose_desired = workspace.sample_many(table_times)[0]
        log = RunLog(
            table_times.copy(),
            pose,
            pose_desired,
            q,
            window.evaluate(steps)[0],
            self.force[:n_log],
            self.coupling[:n_log],
            gains={k: v[:n_log] for k, v in self.gains.items() if np.any(v)},
            every_cycles=every,
        )
        estimates = self.estimates[:n_log]
        replica_spread = None
        if not np.all(np.isnan(estimates)):
            # leg 1's replica (a cycle without its command holds the previous estimate)
            est = estimates[:, 0].copy()
            for k in range(1, n_log):
                if np.isnan(est[k, 0]):
                    est[k] = est[k - 1]
            log.estimates = est
            log.estimate_labels = list(PARAMETER_LABELS)
            log.estimate_truth = true_parameters(plant_params)
            # how far the six replicas' estimates drift apart (0 on a lossless bus)
            rel = np.abs(estimates - estimates[:, :1]) / np.abs(est[:, None])
            per_cycle = np.nan_to_num(rel, nan=0.0).max(axis=(1, 2))
            late = per_cycle[table_times >= workspace.start_s + 1.0 - 1e-12]
            replica_spread = {
                "max": float(per_cycle.max()),
                "max_after_1s": float(late.max()) if late.size else 0.0,
                "end": float(per_cycle[-1]),
            }
        return log, replica_spread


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
        participants: list[tuple[can.BusABC, Callable[[can.Message], None]]] = [
            (controller.bus, controller.handle),
            (emulator.bus, emulator.handle),
            (tap.bus, tap.handle),
        ]
        dropper: FrameDropper | None = None

        def drain() -> bool:
            handled = False
            busy = True
            while busy:
                busy = False
                for bus, handle in participants:
                    while (msg := bus.recv(timeout=0)) is not None:
                        busy = handled = True
                        if dropper is not None and dropper.drops(msg):
                            continue
                        handle(msg)
            return handled

        # python-can's virtual bus delivers inside send(): one drain is the whole exchange. A
        # kernel bus (SocketCAN) delivers a moment later, so there the loop also waits until
        # the step is done and the bus has been quiet for KERNEL_QUIET_S (bounded by
        # KERNEL_GIVE_UP_S, after which the deadline hook closes the cycle as usual).
        kernel_bus = cfg.bus.interface != "virtual"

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
            participants[0] = (controller.bus, lambda msg: None)  # nobody reads its socket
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
