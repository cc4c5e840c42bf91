"""The emulator node: six leg drives on a CAN bus around a :class:`DrivenPlant`.

Cycle (CiA 402 cyclic synchronous force mode): on SYNC k a drive

1. applies the force command it received after SYNC k-1 (zero-order hold; a drive that got
   none keeps its previous command, and the miss is counted),
2. samples its leg and sends its feedback frame (position, velocity, status) for cycle k,
3. (lock-step) the plant advances one control period under the applied forces.

So a command sent in reply to SYNC k acts from SYNC k+1 on. Nothing here reads a clock: the
plant advances exactly one period per SYNC, which makes lock-step runs bit-identical.
The node owns no bus lifecycle: the caller creates the bus and closes it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import can
import numpy as np

from hil.errors import EncodeError
from hil.protocol.codec import COMMAND, NMT, SYNC, SYNC_FD, UNIT, Decoded, Protocol
from plant_emulator.drive import DrivenPlant

STATUS_OPERATION_ENABLED = 0x27
"""CiA 402 statusword low byte of 'operation enabled' (drive state machine comes with #7)."""
NMT_START = 0x01
"""CANopen NMT command 'start remote node'."""
NMT_OPERATIONAL = 0x05
"""CANopen heartbeat state 'operational'."""
MODE_CST = 10
"""CiA 402 mode 'cyclic synchronous torque/force'."""

TruthHook = Callable[[int, float, np.ndarray, np.ndarray], None]


class EmulatorNode:
    """Six emulated drives answering SYNC with feedback and applying force commands."""

    def __init__(
        self,
        driven: DrivenPlant,
        bus: can.BusABC,
        protocol: Protocol,
        *,
        fd: bool,
        period_s: float,
        legs: tuple[int, ...] = (1, 2, 3, 4, 5, 6),
        on_truth: TruthHook | None = None,
        heartbeat_due: Callable[[int, int], bool] | None = None,
    ) -> None:
        self.driven = driven
        self.bus = bus
        self.protocol = protocol
        self.decoder = protocol.decoder()
        self.fd = fd
        self.period_s = period_s
        self.legs = legs
        self.on_truth = on_truth
        self.heartbeat_due = heartbeat_due  # (leg, cycle) -> send the heartbeat now
        self.cycle = -1
        self.sim_time_s = 0.0
        self._sync_id = protocol.message(SYNC_FD if fd else SYNC).frame_id
        self._nmt_id = protocol.message(NMT).frame_id
        self.started = False
        cmd_pattern = UNIT if fd else COMMAND
        self._cmd_ids = {
            protocol.message(cmd_pattern.format(leg=leg)).frame_id: leg for leg in legs
        }
        self._pending: dict[int, float] = {}
        self._applied = np.zeros(len(legs))
        self.missing_commands: Counter[int] = Counter()
        self.rejected: list[str] = []
        self.unexpected = 0
        self.frames_sent = 0
        self.encode_errors: list[str] = []

    def can_filters(self) -> list[dict[str, int]]:
        """Kernel receive filters: the SYNC and the legs' command frames only."""
        ids = [self._nmt_id, self._sync_id, *self._cmd_ids]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def handle(self, msg: can.Message) -> None:
        """React to one received frame (never raises for a bad frame: it is counted)."""
        frame_id = msg.arbitration_id
        if frame_id == self._nmt_id:
            self._on_nmt(msg)
            return
        if frame_id != self._sync_id and frame_id not in self._cmd_ids:
            self.unexpected += 1  # not ours: a filter would have dropped it
            return
        result = self.decoder.decode(msg)
        if not isinstance(result, Decoded):
            if len(self.rejected) < 1000:
                self.rejected.append(str(result))
            return
        if frame_id == self._sync_id:
            self._on_sync(int(result.values["cycle_counter"]))
        else:
            self._pending[self._cmd_ids[frame_id]] = float(result.values["force_n"])

    def _on_nmt(self, msg: can.Message) -> None:
        """NMT start: answer the first one with one 'operational' heartbeat per drive."""
        result = self.decoder.decode(msg)
        if not isinstance(result, Decoded):
            self.rejected.append(str(result))
            return
        if self.started or result.values["command"] != NMT_START:
            return
        if result.values["node_id"] not in (0, *self.legs):
            return
        self.started = True
        for leg in self.legs:
            hb = self.protocol.encode_heartbeat(leg, state=NMT_OPERATIONAL)
            hb.timestamp = 0.0
            self.bus.send(hb)
            self.frames_sent += 1

    def _on_sync(self, cycle: int) -> None:
        for i, leg in enumerate(self.legs):
            if leg in self._pending:
                self._applied[i] = self._pending[leg]
            elif self.cycle >= 0:
                self.missing_commands[leg] += 1
        self._pending.clear()
        self.driven.command(self._applied)
        self.cycle = cycle
        self.sim_time_s = cycle * self.period_s
        plant = self.driven.plant
        if self.on_truth is not None:
            self.on_truth(cycle, self.sim_time_s, plant.pose, self.driven.drives.force_n.copy())
        pos, vel = self.driven.feedback()
        counter = cycle % 16
        for i, leg in enumerate(self.legs):
            try:
                msg = self.protocol.encode_feedback(
                    leg,
                    position_m=float(pos[i]),
                    velocity_m_s=float(vel[i]),
                    status=STATUS_OPERATION_ENABLED,
                    counter=counter,
                    fd=self.fd,
                )
            except EncodeError as exc:  # leg beyond what the wire carries: counted, not sent
                self.encode_errors.append(f"cycle {cycle}: {exc}")
                continue
            msg.timestamp = self.sim_time_s
            self.bus.send(msg)
            self.frames_sent += 1
        if self.heartbeat_due is not None:
            for leg in self.legs:
                if self.heartbeat_due(leg, cycle):
                    hb = self.protocol.encode_heartbeat(leg, state=NMT_OPERATIONAL)
                    hb.timestamp = self.sim_time_s
                    self.bus.send(hb)
                    self.frames_sent += 1
        self.driven.advance(self.period_s)
