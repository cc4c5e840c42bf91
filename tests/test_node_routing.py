"""The controller node's routing (hil.node.routing): which frame reaches which leg port, and
what the router does with a feedback frame that is late or a second one of the cycle."""

from __future__ import annotations

import itertools

import can

from hil.controllers.base import Desired, make_leg_units
from hil.node.controller_node import ControllerNode
from hil.node.drive import Drive
from hil.node.joint_window import TabledRows
from hil.node.routing import LegPort, neighbours, routes
from hil.protocol.cia402 import State, statusword
from hil.protocol.codec import Protocol

PERIOD_S = 0.001
PROTO = Protocol.load()
_channels = itertools.count()


def _fid(name: str) -> int:
    return PROTO.message(name).frame_id


def _ports(legs: tuple[int, ...], controller: str = "fafs") -> dict[int, LegPort]:
    rows = TabledRows([tuple(Desired(3.5, 0.0, 0.0) for _ in range(6)) for _ in range(5)])
    units = make_leg_units(controller, period_s=PERIOD_S)
    ports = {}
    for leg in legs:
        port = LegPort(leg, units[leg - 1], rows.column(leg), *neighbours(leg), Drive(leg))
        if units[leg - 1].needs_all_feedback:
            port.desired_all = rows
        ports[leg] = port
    return ports


def test_a_node_hosting_three_legs_routes_each_frame_to_the_ports_that_may_see_it() -> None:
    ports = _ports((1, 2, 3))
    table = routes(ports, PROTO, fd=True, leg_count=6)
    assert {fid: p.leg for fid, p in table.feedback.items()} == {
        _fid(f"FEEDBACK_FD_{leg}"): leg for leg in (1, 2, 3)
    }
    listeners = {fid: (leg, sorted(p.leg for p in ps)) for fid, (leg, ps) in table.exchange.items()}
    assert listeners == {
        _fid("UNIT_6"): (6, [1]),  # leg 1's neighbours are 6 and 2 (eq. 9 wraps)
        _fid("UNIT_1"): (1, [2]),
        _fid("UNIT_2"): (2, [1, 3]),
        _fid("UNIT_3"): (3, [2]),
        _fid("UNIT_4"): (4, [3]),
    }
    assert table.other_feedback == {_fid(f"FEEDBACK_FD_{leg}"): leg for leg in (4, 5, 6)}
    assert table.feedback_all == {}
    assert table.commands == {_fid(f"UNIT_{leg}"): leg for leg in range(1, 7)}


def test_an_all_feedback_unit_listens_to_every_legs_feedback() -> None:
    ports = _ports((1, 2), controller="as")
    table = routes(ports, PROTO, fd=False, leg_count=6)
    assert table.feedback == {} and table.other_feedback == {}
    assert set(table.feedback_all) == {_fid(f"FEEDBACK_{leg}") for leg in range(1, 7)}
    assert all(sorted(p.leg for p in ps) == [1, 2] for _, ps in table.feedback_all.values())
    assert set(table.exchange) == {_fid(f"EXCHANGE_{leg}") for leg in (6, 1, 2, 3)}


def _feedback(leg: int, counter: int, state: State) -> can.Message:
    return PROTO.encode_feedback(
        leg,
        position_m=3.5,
        velocity_m_s=0.0,
        status=statusword(state),
        counter=counter % 16,
        fd=True,
    )


def test_a_late_or_second_feedback_is_counted_and_never_commanded() -> None:
    channel = f"node-routing-{next(_channels)}"
    with (
        can.Bus(interface="virtual", channel=channel, receive_own_messages=True) as bus,
        can.Bus(interface="virtual", channel=channel) as peer,
    ):
        units = make_leg_units("fafs", period_s=PERIOD_S)
        rows = [tuple(Desired(3.5, 0.0, 0.0) for _ in range(6))] * 10
        node = ControllerNode(
            {1: units[0]}, rows, bus, PROTO, fd=True, period_s=PERIOD_S, force_limit_n=5e4
        )
        node.send_sync(0)
        node.send_sync(1)
        while peer.recv(timeout=0) is not None:
            pass
        port = node.ports[1]
        node.handle(_feedback(1, 0, State.READY_TO_SWITCH_ON))  # cycle 0's, in cycle 1: late
        assert port.stats.feedback_late == 1 and port.stats.feedback_missing == 1
        assert port.drive.state is State.READY_TO_SWITCH_ON  # the drive's state is news
        assert peer.recv(timeout=0) is None  # nothing sent on a late feedback
        node.handle(_feedback(1, 1, State.SWITCHED_ON))  # cycle 1's: the handshake answers
        command = peer.recv(timeout=0)
        assert command is not None and command.arbitration_id == _fid("UNIT_1")
        node.handle(_feedback(1, 1, State.SWITCHED_ON))  # a copy: refused by the decoder
        assert node.rejections["stale"] == 1
        node.router.on_feedback(port, (1, statusword(State.SWITCHED_ON), 3.5, 0.0))  # a 2nd
        assert port.stats.feedback_missing == 2 and port.stats.feedback_late == 1
        assert peer.recv(timeout=0) is None  # one command per cycle
        assert node.watched_states[1] is State.SWITCHED_ON
