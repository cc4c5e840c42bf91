"""The in-process lock-step bus (hil/bus/lockstep_bus.py): python-can's virtual bus semantics
the loop relies on, and the same frames, in the same order, to every participant of a lock-step
run as python-can's virtual bus (``BusConfig("virtual")``, the default) delivers."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import can
import numpy as np
import pytest

from hil.bus.lockstep_bus import LockstepBus
from hil.errors import ConfigError
from hil.node.controller_node import ControllerNode
from hil.runs.collect import RecorderTap
from hil.runs.lockstep import BusConfig, LoopConfig, RunResult, run_lockstep
from plant_emulator.node import EmulatorNode

Frame = tuple[Any, ...]


def _fields(msg: can.Message) -> Frame:
    """Everything a receiver can read of a frame but the channel's name (fresh per run)."""
    return (
        msg.timestamp,
        msg.arbitration_id,
        bytes(msg.data),
        msg.dlc,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
        msg.is_rx,
    )


@pytest.fixture
def channel() -> Iterator[str]:
    yield f"lockstep-test-{uuid.uuid4().hex[:8]}"


def _open(channel: str, **kw: Any) -> LockstepBus:
    return LockstepBus(channel, **kw)


# --- the bus's own semantics ----------------------------------------------------------------
def test_frames_reach_every_other_receiver_in_send_order(channel: str) -> None:
    a, b, c = _open(channel), _open(channel), _open(channel)
    try:
        for k in range(5):
            a.send(can.Message(arbitration_id=0x100 + k, data=[k], timestamp=k * 0.001))
        c.send(can.Message(arbitration_id=0x200, data=b"\x01\x02", timestamp=0.5))
        assert a.recv(timeout=0).arbitration_id == 0x200  # type: ignore[union-attr]
        assert a.recv(timeout=0) is None  # no own frame without receive_own_messages
        for bus in (b,):
            ids = [bus.recv(timeout=0).arbitration_id for _ in range(6)]  # type: ignore[union-attr]
            assert ids == [0x100, 0x101, 0x102, 0x103, 0x104, 0x200]
        got = [c.recv(timeout=0) for _ in range(5)]
        assert [m.timestamp for m in got] == [k * 0.001 for k in range(5)]  # type: ignore[union-attr]
        assert all(m.is_rx and m.channel == channel for m in got)  # type: ignore[union-attr]
        assert c.recv(timeout=0) is None
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_own_frames_come_back_marked_as_sent(channel: str) -> None:
    own, other = _open(channel, receive_own_messages=True), _open(channel)
    try:
        own.send(can.Message(arbitration_id=0x10, data=b"\xaa", is_extended_id=False))
        mine, theirs = own.recv(timeout=0), other.recv(timeout=0)
        assert mine is not None and theirs is not None
        assert (mine.is_rx, theirs.is_rx) == (False, True)
        assert _fields(mine)[:-1] == _fields(theirs)[:-1]
    finally:
        own.shutdown()
        other.shutdown()


def test_each_receiver_gets_its_own_copy(channel: str) -> None:
    a, b, c = _open(channel), _open(channel), _open(channel)
    try:
        sent = can.Message(arbitration_id=0x11, data=bytearray(b"\x01\x02\x03"))
        a.send(sent)
        sent.data[0] = 0xFF  # the sender reuses its frame: what was sent stays sent
        got_b, got_c = b.recv(timeout=0), c.recv(timeout=0)
        assert got_b is not None and got_c is not None
        got_b.data[1] = 0xEE
        assert bytes(got_c.data) == b"\x01\x02\x03"
        assert got_b is not got_c and got_b is not sent
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_filters_skip_what_does_not_match_without_ending_the_drain(channel: str) -> None:
    """python-can's software filter returns None from recv(timeout=0) at the first frame that
    does not match; this bus skips it and returns the next one that does."""
    tx = _open(channel)
    rx = _open(channel, can_filters=[{"can_id": 0x20, "can_mask": 0x7FF, "extended": False}])
    try:
        for fid in (0x21, 0x22, 0x20, 0x23, 0x20):
            tx.send(can.Message(arbitration_id=fid, is_extended_id=False, data=[fid]))
        got = [rx.recv(timeout=0), rx.recv(timeout=0), rx.recv(timeout=0)]
        assert [m.arbitration_id if m else None for m in got] == [0x20, 0x20, None]
        rx.set_filters(None)
        tx.send(can.Message(arbitration_id=0x30))
        assert rx.recv(timeout=0).arbitration_id == 0x30  # type: ignore[union-attr]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_blocking_recv_wakes_for_a_frame_from_another_thread(channel: str) -> None:
    tx, rx = _open(channel), _open(channel)
    try:

        def later() -> None:
            time.sleep(0.05)
            tx.send(can.Message(arbitration_id=0x42))

        sender = threading.Thread(target=later)
        sender.start()
        got = rx.recv(timeout=30.0)  # generous: only that it comes, not how fast
        sender.join()
        assert got is not None and got.arbitration_id == 0x42
        assert rx.recv(timeout=0.01) is None  # and a timeout with nothing sent is None
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_closed_bus_refuses_and_leaves_the_channel(channel: str) -> None:
    a, b = _open(channel), _open(channel)
    a.send(can.Message(arbitration_id=0x7))  # waiting in b's queue when b closes
    b.shutdown()
    with pytest.raises(can.CanOperationError, match="closed"):
        b.send(can.Message())
    with pytest.raises(can.CanOperationError, match="closed"):
        b.recv(timeout=0)
    a.send(can.Message())  # heard by nobody now, as on a bus whose other nodes have gone
    a.shutdown()
    fresh = _open(channel)  # the channel was forgotten with its last receiver
    try:
        assert fresh._receivers == [fresh]
    finally:
        fresh.shutdown()


def test_the_lockstep_interface_refuses_wall_clock_stamps() -> None:
    with pytest.raises(ConfigError, match=r"lockstep.*simulated clock"):
        BusConfig("lockstep").open(fd=True, wall_clock=True)


# --- a lock-step run: the same frames as through python-can's virtual bus --------------------
def _odd_frames(cycle: int) -> list[can.Message]:
    """Frames of every flag a foreign node could send (none of them valid for the loop)."""
    if cycle % 25 != 7:
        return []
    return [
        can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x01"),
        can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x0, is_error_frame=True, is_extended_id=False),
        can.Message(
            arbitration_id=0x7F0,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            data=bytes(range(12)),
            dlc=12,
        ),
        can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x00" * 8, timestamp=-1.0),
    ]


def _received(
    monkeypatch: pytest.MonkeyPatch, cfg: LoopConfig, **kw: Any
) -> tuple[RunResult, dict[str, list[Frame]]]:
    """Run ``cfg``; every frame each participant's handler was given, in the order given."""
    seen: dict[str, list[Frame]] = {"controller": [], "emulator": [], "tap": []}
    with monkeypatch.context() as patch:
        for name, cls in (
            ("controller", ControllerNode),
            ("emulator", EmulatorNode),
            ("tap", RecorderTap),
        ):
            orig = cls.handle

            def handle(self: Any, msg: can.Message, _o: Any = orig, _s: Any = seen[name]) -> None:
                _s.append(_fields(msg))
                _o(self, msg)

            patch.setattr(cls, "handle", handle)
        return run_lockstep(cfg, **kw), seen


def _untimed(stats: dict[str, Any]) -> dict[str, Any]:
    """A run's statistics without the wall-clock ones (the trajectory's block timings)."""
    desired = {k: v for k, v in stats["desired_trajectory"].items() if not k.endswith("_us")}
    return {**stats, "desired_trajectory": desired}


CASES: dict[str, dict[str, Any]] = {
    "fafs-fd": {"duration_s": 0.4},
    "pid-classical": {"duration_s": 0.4, "profile": "classical-1M", "controller": "pid"},
    "as-lossy-faulty": {
        "duration_s": 0.3,
        "controller": "as",
        "frame_loss": 0.02,
        # the losses would (rightly) stop the run early: here they only warn
        "monitor": {n: {"reaction": "warn"} for n in ("crc_failure", "counter_jump", "stale")},
        "frame_loss_seed": 5,
        "faults": {
            "seed": 2,
            "fault": [
                {"kind": "delay", "messages": ["UNIT_{leg}"], "direction": "rx",
                 "from_cycle": 40, "to_cycle": 90, "probability": 0.5, "delay_periods": 2},
                {"kind": "duplicate", "messages": ["HEARTBEAT_{leg}"], "direction": "tx"},
                {"kind": "corrupt", "messages": ["COMMAND_1"], "direction": "rx",
                 "from_cycle": 100, "to_cycle": 120},
            ],
        },
    },
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_run_hands_every_participant_the_same_frames_as_the_virtual_bus(
    monkeypatch: pytest.MonkeyPatch, case: str
) -> None:
    cfg = LoopConfig(**CASES[case])
    injector = _odd_frames if case == "fafs-fd" else None
    virtual, on_virtual = _received(
        monkeypatch, replace(cfg, bus=BusConfig("virtual")), injector=injector
    )
    fast, on_lockstep = _received(
        monkeypatch, replace(cfg, bus=BusConfig("lockstep")), injector=injector
    )
    for name in ("controller", "emulator", "tap"):
        assert len(on_virtual[name]) > 100, name  # the run did exchange frames
        assert on_lockstep[name] == on_virtual[name], name
    assert fast.stats["frames_on_bus"] == virtual.stats["frames_on_bus"] == len(on_virtual["tap"])
    assert fast.digest() == virtual.digest()
    assert fast.frames == virtual.frames
    assert _untimed(fast.stats) == _untimed(virtual.stats)
    for key in ("t_s", "pose", "q", "force", "coupling"):
        np.testing.assert_array_equal(getattr(fast.log, key), getattr(virtual.log, key))
    if injector is not None:  # the odd frames went round too (the tap saw every one of them)
        odd = {m.arbitration_id for m in _odd_frames(7)}
        assert odd <= {f[1] for f in on_lockstep["tap"]}
    if case == "as-lossy-faulty":
        assert fast.stats["frames_dropped"] > 0 and fast.stats["faults"]
