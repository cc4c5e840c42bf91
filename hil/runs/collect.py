"""What a lock-step run collects besides the frames' effects: the recorder tap (every frame on
the bus, kept, hashed and recorded) and the run logger (what the figures and Table 2 read)."""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from hil.controllers.base import LegUnit
from hil.controllers.regressor import ESTIMATE_KEYS, PARAMETER_LABELS, true_parameters
from hil.logs.record import McapRecorder
from hil.logs.runlog import RUNLOG_MAX_ROWS, RunLog, log_every
from hil.platform.kinematics import Kinematics
from hil.platform.params import PlatformParams
from hil.protocol.codec import Decoded, Protocol

if TYPE_CHECKING:
    from hil.runs.lockstep import RunSetup

GAIN_KEYS = ("K_r_hat", "D_M_hat", "D_C_hat", "D_G_hat")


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
