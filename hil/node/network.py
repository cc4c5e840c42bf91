"""The controller node's network: the bus it owns, NMT, heartbeat presence and the SYNC.

As in python ``canopen`` (``Network(bus=...)`` owns the bus; its NMT master and SYNC producer
are separate objects), :class:`Network` is the one that sends: every frame of the node goes
through :meth:`Network.send`, which stamps it with the cycle's time and tells the decoder the
alive counter of a frame of ours that will come back (a co-hosted neighbour's exchange).

* **NMT.** The SYNC master sends 'start all nodes' (repeated until every node answered,
  :meth:`ready`) and, after the run, 'stop all nodes'; another controller node answers the
  start with its legs' heartbeats and ends its loop on the stop (:attr:`stopped`).
* **Presence.** The master counts every drive's and every other leg unit's heartbeat
  (state operational) and names the ones missing (:meth:`missing`).
* **SYNC.** The master sends SYNC k; another node unwraps the master's CiA 301 counter
  (1..240) into the cycle (:class:`hil.protocol.sync.CycleUnwrapper`); a repeat or an older
  SYNC is counted (``stale_sync``) and ignored.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping

import can

from hil.bounded_log import BoundedLog
from hil.node.setup import NodeSetup
from hil.protocol.codec import (
    EXCHANGE,
    HEARTBEAT,
    NMT,
    SYNC,
    SYNC_FD,
    UNIT,
    UNIT_HEARTBEAT,
)
from hil.protocol.layout import COUNTER_SIGNAL
from hil.protocol.sync import CycleUnwrapper

NMT_START = 0x01
NMT_STOP = 0x02
NMT_OPERATIONAL = 0x05


class Network:
    """Bus, NMT and SYNC of one controller node hosting legs ``legs``."""

    def __init__(self, bus: can.BusABC, setup: NodeSetup, legs: Iterable[int]) -> None:
        protocol = self.protocol = setup.protocol
        self.bus = bus
        self.decoder = setup.decoder
        self.fd = fd = setup.fd
        self.period_s = setup.period_s
        self.sync_master = setup.sync_master
        self.legs = tuple(legs)
        self.nmt_id = protocol.message(NMT).frame_id
        self.sync_id = protocol.message(SYNC_FD if fd else SYNC).frame_id
        self.started = False
        self.stopped = False  # NMT stop received (a node that is not the master)
        self.present: set[str] = set()  # nodes whose heartbeat answered the NMT start
        self.heartbeats = self._heartbeat_ids(setup.leg_count)
        self.expected_nodes = frozenset(self.heartbeats.values())
        self._sync_cycles = CycleUnwrapper()  # a non-master: the master's SYNC counters
        unit = UNIT if fd else EXCHANGE
        self._own_unit_ids = frozenset(
            protocol.message(unit.format(leg=leg)).frame_id for leg in self.legs
        )
        start = protocol.message(unit.format(leg=1)).signal(COUNTER_SIGNAL).start
        self._unit_counter_at = divmod(start, 8)  # (byte, bit) of the alive counter

    def _heartbeat_ids(self, leg_count: int) -> dict[int, str]:
        """Frame id -> node name of every heartbeat the master waits for: each drive's and
        each leg unit another process hosts."""
        protocol = self.protocol
        ids = {
            protocol.message(HEARTBEAT.format(leg=leg)).frame_id: f"DRIVE_{leg}"
            for leg in range(1, leg_count + 1)
        }
        ids.update(
            {
                protocol.message(UNIT_HEARTBEAT.format(leg=leg)).frame_id: f"LEG_UNIT_{leg}"
                for leg in range(1, leg_count + 1)
                if leg not in self.legs
            }
        )
        return ids

    def send(self, msg: can.Message, cycle: int) -> None:
        """Send a frame of cycle ``cycle`` (its timestamp: the cycle's time)."""
        msg.timestamp = (cycle if cycle > 0 else 0) * self.period_s
        fid = msg.arbitration_id
        if fid in self._own_unit_ids:
            # our own unit frame comes back (a co-hosted neighbour's exchange): it must carry
            # exactly this alive counter. A cycle this node skipped (a law that gave no force,
            # a deadline) is then no counter gap, which would read as frames lost on the bus,
            # while a replay or a copy of our frame is still refused as stale
            byte, shift = self._unit_counter_at
            self.decoder.expect(fid, (msg.data[byte] >> shift) & 0x0F)
        self.bus.send(msg)

    def send_sync(self, cycle: int) -> None:
        self.send(self.protocol.encode_sync(cycle, fd=self.fd), cycle)

    # --- NMT and presence ----------------------------------------------------------------------
    def start(self, cycle: int) -> None:
        """Master: NMT 'start all nodes'; the master's own units answer like every node."""
        self.send(self.protocol.encode(NMT, {"command": NMT_START, "node_id": 0}), cycle)
        self.announce(cycle)

    def stop(self, cycle: int) -> None:
        """Master: NMT 'stop all nodes'."""
        self.send(self.protocol.encode(NMT, {"command": NMT_STOP, "node_id": 0}), cycle)

    def announce(self, cycle: int) -> None:
        """Our legs' heartbeats, once: operational."""
        if self.started:
            return
        self.started = True
        for leg in self.legs:
            frame = self.protocol.encode(UNIT_HEARTBEAT.format(leg=leg), {"state": NMT_OPERATIONAL})
            self.send(frame, cycle)

    def on_nmt(self, values: Mapping[str, object], cycle: int) -> None:
        """An NMT command (a node that is not the master answers it)."""
        if self.sync_master:
            return
        command = values["command"]
        if command == NMT_START:
            self.announce(cycle)
        elif command == NMT_STOP:
            self.stopped = True

    def on_heartbeat(self, node: str, values: Mapping[str, object]) -> None:
        if values["state"] == NMT_OPERATIONAL:
            self.present.add(node)

    def ready(self) -> bool:
        return self.expected_nodes <= self.present

    def missing(self) -> list[str]:
        return sorted(self.expected_nodes - self.present)

    # --- SYNC consumer -------------------------------------------------------------------------
    def sync_cycle(
        self, counter: int, cycle: int, rejections: Counter[str], rejected: BoundedLog[str]
    ) -> int | None:
        """The master's SYNC counter ``counter`` received at cycle ``cycle``: the new cycle,
        or ``None`` for a repeat or an older SYNC (counted and ignored). SYNCs lost in between
        are cycles without a command."""
        sync = self._sync_cycles.update(counter)
        if sync.stale:
            rejections["stale_sync"] += 1
            rejected.append(
                f"SYNC counter {counter} (cycle {sync.cycle}) after cycle {cycle}: "
                "a repeat or an older SYNC, ignored"
            )
            return None
        return sync.cycle

    def subscriptions(self, legs: Iterable[int], command_ids: Mapping[int, int]) -> set[int]:
        """What the network part listens to: NMT; SYNC (not the master); the master: other
        legs' commands (``command_ids``: frame id -> leg) and every heartbeat."""
        ids = {self.nmt_id}
        if not self.sync_master:
            ids.add(self.sync_id)
        else:
            hosted = set(legs)
            ids |= {fid for fid, leg in command_ids.items() if leg not in hosted}
            ids |= set(self.heartbeats)
        return ids
