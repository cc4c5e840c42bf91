"""The SYNC from the kernel's broadcast manager (hil/bus/kernel_sync.py) on real vcan: the frames
the BCM task sends, captured by a raw socket, are the Python master's SYNCs byte for byte
(``protocol.encode_sync(k)`` in order) over more than two wraps of the CiA 301 counter. The
period is measured from kernel timestamps and printed; only consistency is asserted."""

from __future__ import annotations

import itertools
import socket
import statistics
import time
from collections.abc import Callable

import can
import pytest
from can.interfaces.socketcan import CyclicSendTask

from hil.bus.kernel_sync import start_kernel_sync
from hil.protocol.codec import Protocol
from hil.protocol.sync import SYNC_COUNTER_OVERFLOW, CycleUnwrapper
from tests.socketcan.support import recv_n

PROTOCOL = Protocol.load()
CYCLES = 2 * SYNC_COUNTER_OVERFLOW + 20  # >= 480 cycles: across two wraps of the counter
PERIOD_S = 0.002
SENTINEL_ID = 0x7FF
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def _listener(make: Callable[..., can.BusABC], channel: str, fd: bool) -> can.BusABC:
    sync_id = PROTOCOL.message("SYNC_FD" if fd else "SYNC").frame_id
    bus = make(
        channel,
        fd=fd,
        can_filters=[
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (sync_id, SENTINEL_ID)
        ],
    )
    sock = bus.socket  # type: ignore[attr-defined]
    try:  # a large receive buffer: the (13x slower) guest reader must not lose a frame
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
    return bus


def _until_sentinel(bus: can.BusABC, sender: can.BusABC) -> list[can.Message]:
    """Every frame up to a sentinel sent now (frames on one interface arrive in order)."""
    sender.send(can.Message(arbitration_id=SENTINEL_ID, data=b"", is_extended_id=False))
    got: list[can.Message] = []
    while True:
        (msg,) = recv_n(bus, 1)
        if msg.arbitration_id == SENTINEL_ID:
            return got
        got.append(msg)


def _expected(first: int, n: int, fd: bool) -> list[bytes]:
    return [bytes(PROTOCOL.encode_sync(first + k, fd=fd).data) for k in range(n)]


@pytest.mark.parametrize("fd", [True, False], ids=["SYNC_FD", "SYNC"])
def test_kernel_sync_frames_are_the_python_master_sync_byte_for_byte(
    socketcan_bus: Callable[..., can.BusABC],
    vcan_channel: str,
    vcan_classical_channel: str,
    fd: bool,
) -> None:
    channel = vcan_channel if fd else vcan_classical_channel
    rx = _listener(socketcan_bus, channel, fd)
    tx = socketcan_bus(channel, fd=fd)
    kernel = start_kernel_sync(tx, PROTOCOL, fd, PERIOD_S)
    assert isinstance(kernel.task, CyclicSendTask)  # the BCM's, not python-can's thread
    try:
        frames = recv_n(rx, CYCLES)
    finally:
        kernel.stop()
    frames += _until_sentinel(rx, tx)  # SYNCs still on their way when it stopped
    kernel.stop()  # a second stop is a no-op
    time.sleep(50 * PERIOD_S)  # a task still running would send a SYNC in this time
    assert _until_sentinel(rx, tx) == []  # none came after the stop

    assert [bytes(m.data) for m in frames] == _expected(0, len(frames), fd)
    assert all((m.is_fd, m.bitrate_switch) == (fd, fd) for m in frames)
    unwrap = CycleUnwrapper()
    cycles = [unwrap.update(int(m.data[2])).cycle for m in frames]
    assert cycles == list(range(len(frames))) and unwrap.lost == unwrap.stale == 0

    stamps = [m.timestamp for m in frames]  # the kernel's receive time stamps
    intervals = [b - a for a, b in itertools.pairwise(stamps)]
    assert all(dt >= 0 for dt in intervals)  # in the kernel's order
    span = stamps[-1] - stamps[0]
    mean = span / len(intervals)
    assert min(intervals) <= mean <= max(intervals)
    print(
        f"kernel SYNC ({'FD' if fd else 'classical'}) over {len(frames)} cycles: set "
        f"{PERIOD_S * 1e3:g} ms, measured mean {mean * 1e3:.4f} ms, median "
        f"{statistics.median(intervals) * 1e3:.4f} ms, min {min(intervals) * 1e3:.4f} ms, "
        f"max {max(intervals) * 1e3:.4f} ms (kernel time stamps)"
    )


def test_kernel_sync_starts_at_any_cycle_and_goes_across_the_wrap(
    socketcan_bus: Callable[..., can.BusABC], vcan_channel: str
) -> None:
    rx = _listener(socketcan_bus, vcan_channel, True)
    tx = socketcan_bus(vcan_channel, fd=True)
    first = 3 * SYNC_COUNTER_OVERFLOW - 5  # cycle 715, counter 236: wraps after 5 frames
    with start_kernel_sync(tx, PROTOCOL, True, PERIOD_S, first_cycle=first) as kernel:
        frames = recv_n(rx, 30)
    frames += _until_sentinel(rx, tx)
    assert kernel.stopped
    assert [bytes(m.data) for m in frames] == _expected(first, len(frames), True)
    assert [m.data[2] for m in frames[:7]] == [236, 237, 238, 239, 240, 1, 2]


def test_kernel_sync_stop_after_the_bus_shutdown_is_harmless(
    socketcan_bus: Callable[..., can.BusABC], vcan_channel: str
) -> None:
    tx = socketcan_bus(vcan_channel, fd=True)
    kernel = start_kernel_sync(tx, PROTOCOL, True, PERIOD_S)
    tx.shutdown()  # stops the bus's periodic tasks, closes the BCM socket
    kernel.stop()
    assert kernel.stopped
