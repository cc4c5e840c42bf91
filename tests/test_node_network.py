"""The controller node's network part (hil.node.network): NMT start/stop, heartbeat presence,
the SYNC consumer, and what every frame sent carries. Scripted exchanges on python-can's
virtual bus (an independent decoder reads what was sent)."""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Iterator

import can
import pytest

from hil.bounded_log import BoundedLog
from hil.node.network import NMT_OPERATIONAL, NMT_START, NMT_STOP, Network
from hil.node.setup import NodeSetup
from hil.protocol.codec import Decoded, Protocol

PERIOD_S = 0.001
_channels = itertools.count()


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"node-network-test-{next(_channels)}"
    with (
        can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as node_bus,
        can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as peer,
    ):
        yield node_bus, peer


def _network(bus: can.BusABC, *, master: bool, legs: tuple[int, ...] = (1, 2)) -> Network:
    proto = Protocol.load()
    return Network(bus, NodeSetup(proto, proto.decoder(), True, PERIOD_S, master), legs)


def _received(peer: can.BusABC) -> list[tuple[str, dict[str, float], float]]:
    """What the peer saw, decoded by a fresh decoder each (no counter history): (message,
    values, timestamp)."""
    proto = Protocol.load()
    out = []
    while (msg := peer.recv(timeout=0)) is not None:
        result = proto.decoder().decode(msg)
        assert isinstance(result, Decoded), result
        out.append((result.name, dict(result.values), msg.timestamp))
    return out


def test_the_master_starts_the_network_and_counts_who_answered(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    bus, peer = buses
    net = _network(bus, master=True, legs=(1, 2, 3))
    expected = {f"DRIVE_{i}" for i in range(1, 7)} | {f"LEG_UNIT_{i}" for i in (4, 5, 6)}
    assert net.expected_nodes == expected and not net.ready()
    net.start(-1)
    net.start(-1)  # repeated until every node answered: our heartbeats go once
    sent = _received(peer)
    assert [name for name, _, _ in sent] == [
        "NMT",
        "UNIT_HEARTBEAT_1",
        "UNIT_HEARTBEAT_2",
        "UNIT_HEARTBEAT_3",
        "NMT",
    ]
    assert sent[0][1]["command"] == NMT_START and sent[0][1]["node_id"] == 0
    assert all(v["state"] == NMT_OPERATIONAL for name, v, _ in sent if "HEARTBEAT" in name)
    for node in sorted(expected - {"DRIVE_6"}):
        net.on_heartbeat(node, {"state": NMT_OPERATIONAL})
    net.on_heartbeat("DRIVE_6", {"state": 0x7F})  # pre-operational: not yet
    assert not net.ready() and net.missing() == ["DRIVE_6"]
    net.on_heartbeat("DRIVE_6", {"state": NMT_OPERATIONAL})
    assert net.ready() and net.missing() == []
    net.stop(10)
    assert _received(peer) == [("NMT", {"command": NMT_STOP, "node_id": 0}, 10 * PERIOD_S)]


def test_another_node_answers_nmt_and_ends_on_stop(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    bus, peer = buses
    net = _network(bus, master=False, legs=(4, 5, 6))
    assert net.expected_nodes >= {"DRIVE_1"} and "LEG_UNIT_4" not in net.expected_nodes
    net.on_nmt({"command": NMT_START, "node_id": 0}, -1)
    assert [n for n, _, _ in _received(peer)] == [f"UNIT_HEARTBEAT_{i}" for i in (4, 5, 6)]
    assert not net.stopped
    net.on_nmt({"command": NMT_STOP, "node_id": 0}, 7)
    assert net.stopped


def test_the_sync_consumer_unwraps_and_refuses_a_repeat(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    net = _network(buses[0], master=False)
    rejections: Counter[str] = Counter()
    rejected: BoundedLog[str] = BoundedLog()
    cycles = [net.sync_cycle(c, -1, rejections, rejected) for c in (1, 2, 3)]
    assert cycles == [0, 1, 2]
    assert net.sync_cycle(3, 2, rejections, rejected) is None  # a repeat: ignored
    assert rejections == Counter({"stale_sync": 1}) and "a repeat or an older SYNC" in rejected[0]
    assert net.sync_cycle(5, 2, rejections, rejected) == 4  # one lost: a cycle skipped


def test_every_frame_carries_its_cycles_time_and_our_echo_is_expected(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    """A frame of ours that comes back (a co-hosted neighbour's exchange) must carry the
    counter we sent: a cycle we skipped is no counter gap for the decoder."""
    bus, peer = buses
    net = _network(bus, master=True, legs=(1, 2))
    proto = net.protocol

    def unit(counter: int) -> can.Message:
        return proto.encode_unit_frame(
            2, force_n=0.0, controlword=6, mode=10, c_dq=0.0, c_dq_rate=0.0, counter=counter
        )

    net.send_sync(5)
    for cycle in (5, 9):  # cycles 6 to 8 skipped
        frame = unit(cycle % 16)
        net.send(frame, cycle)
        assert frame.timestamp == cycle * PERIOD_S
        assert isinstance(net.decoder.decode(frame), Decoded)  # our frame back
    assert net.decoder.jumps_accepted == 0 and net.decoder.rejections.total() == 0
    names = [(n, round(t / PERIOD_S)) for n, _, t in _received(peer)]
    assert names == [("SYNC_FD", 5), ("UNIT_2", 5), ("UNIT_2", 9)]
