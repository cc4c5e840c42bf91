"""What real SocketCAN does that python-can's ``virtual`` bus hides.

Each test states one kernel behaviour the controller and the emulator will rely on (or must
cope with). No test depends on wall-clock timing: a frame that must arrive is waited for with
a generous timeout that only a failing test ever uses, and a frame that must NOT arrive is
checked with a sentinel: frames on one vcan interface reach a socket in the order they were
sent, so once a sentinel sent after it has arrived, an earlier frame can no longer turn up.

SocketCAN semantics established here (Linux 6.1, python-can 4.6):

* Local loopback (``CAN_RAW_LOOPBACK``, python-can ``local_loopback=True``, the default): a
  frame sent on a socket is delivered to every *other* CAN_RAW socket on the same interface of
  this host, as if it had come from the bus.
* Own messages (``CAN_RAW_RECV_OWN_MSGS``, python-can ``receive_own_messages=False`` by
  default): the *sending* socket does not get its own frame back unless asked for. With it on,
  the echo carries ``MSG_CONFIRM``. It rides on local loopback: with loopback off, no echo.
* python-can's ``Message.is_rx`` is ``not MSG_DONTROUTE``, and on vcan every frame was made on
  this host, so ``is_rx`` is False for frames from *other* local sockets too: it cannot tell an
  own echo from a peer's frame here. ``MSG_CONFIRM`` on the raw socket can.
* Kernel filters (``can_filters``) are applied in the kernel: non-matching frames are never
  queued on the socket, so the process does not even wake up for them.
* CAN FD needs both an FD-capable interface (MTU 72) and a socket with ``CAN_RAW_FD_FRAMES``
  (python-can ``fd=True``). Otherwise the send fails with EINVAL, which python-can raises as
  ``CanOperationError`` with ``error_code == errno.EINVAL`` (22). A socket without FD enabled
  silently never receives FD frames.
* A full TX queue gives ENOBUFS (105): python-can raises ``CanOperationError`` with
  ``error_code == errno.ENOBUFS`` at once, even when ``send`` was given a timeout; the refused
  frame is not looped back to local listeners. vcan itself never queues, so the tier shapes
  an interface with a tbf qdisc to get a queue that fills (see tools/vcan/setup-ifaces.sh).
* A full *socket send buffer* is different: python-can's ``send`` ``select()``s for
  writability first and raises ``CanOperationError("Transmit buffer full")`` with
  ``error_code is None`` after ``timeout`` (default 0: at once). The limit is per socket.
* An interface that is down gives ENETDOWN (100), again as ``CanOperationError``.
"""

from __future__ import annotations

import errno
import socket
from typing import Any

import can
import pytest

from tests.socketcan.support import LeakWatch, ids, pending, recv_n

SENTINEL_ID = 0x7FF


def sentinel(**kwargs: Any) -> can.Message:
    return can.Message(arbitration_id=SENTINEL_ID, is_extended_id=False, data=b"END", **kwargs)


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


def test_two_buses_exchange_classical_frames(socketcan_bus, vcan_channel):
    a = socketcan_bus(vcan_channel)
    b = socketcan_bus(vcan_channel)
    sent = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x1ABCDE01, is_extended_id=True, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x456, is_extended_id=False, is_remote_frame=True, dlc=4),
    ]
    for msg in sent:
        a.send(msg)
    got = recv_n(b, len(sent))
    for want, have in zip(sent, got, strict=True):
        assert have.arbitration_id == want.arbitration_id
        assert have.is_extended_id == want.is_extended_id
        assert have.is_remote_frame == want.is_remote_frame
        assert have.dlc == want.dlc
        assert bytes(have.data) == (b"" if want.is_remote_frame else bytes(want.data))
        assert not have.is_fd
        assert have.channel == vcan_channel
        assert have.timestamp > 0  # kernel receive timestamp (SO_TIMESTAMPNS)
    assert [m.timestamp for m in got] == sorted(m.timestamp for m in got)

    b.send(std(0x321, b"reply"))
    (reply,) = recv_n(a, 1)
    assert (reply.arbitration_id, bytes(reply.data)) == (0x321, b"reply")
    assert not pending(a) and not pending(b)


def test_sender_does_not_receive_its_own_frames_by_default(socketcan_bus, vcan_channel):
    a = socketcan_bus(vcan_channel)  # receive_own_messages=False, local_loopback=True
    b = socketcan_bus(vcan_channel)
    a.send(std(0x100, b"from-a"))
    b.send(sentinel())

    # Local loopback: another socket on this host sees A's frame (then B's sentinel is B's own,
    # so B does not see that).
    (seen_by_b,) = recv_n(b, 1)
    assert seen_by_b.arbitration_id == 0x100
    # A gets B's sentinel, and nothing before it: its own frame did not come back.
    assert ids(recv_n(a, 1)) == [SENTINEL_ID]
    assert not pending(a) and not pending(b)


def test_receive_own_messages_echoes_frames_to_the_sender(socketcan_bus, vcan_channel):
    a = socketcan_bus(vcan_channel, receive_own_messages=True)
    b = socketcan_bus(vcan_channel)
    a.send(std(0x101, b"echo"))
    (echo,) = recv_n(a, 1)
    (peer_copy,) = recv_n(b, 1)
    assert (echo.arbitration_id, bytes(echo.data)) == (0x101, b"echo")
    assert (peer_copy.arbitration_id, bytes(peer_copy.data)) == (0x101, b"echo")
    # python-can's is_rx is "not MSG_DONTROUTE": on vcan every frame was made on this host,
    # so it is False for the peer's copy too. It does not identify own echoes here.
    assert echo.is_rx is False
    assert peer_copy.is_rx is False

    # The raw socket flags do tell them apart: MSG_CONFIRM marks the sender's own echo.
    a.send(std(0x102, b"flags"))
    _, _, own_flags, _ = a.socket.recvmsg(72, 1024)
    _, _, peer_flags, _ = b.socket.recvmsg(72, 1024)
    assert own_flags & socket.MSG_DONTROUTE and own_flags & socket.MSG_CONFIRM
    assert peer_flags & socket.MSG_DONTROUTE and not peer_flags & socket.MSG_CONFIRM
    assert not pending(a) and not pending(b)


def test_without_local_loopback_other_local_sockets_see_nothing(socketcan_bus, vcan_channel):
    quiet = socketcan_bus(vcan_channel, local_loopback=False, receive_own_messages=True)
    listener = socketcan_bus(vcan_channel)
    other = socketcan_bus(vcan_channel)
    quiet.send(std(0x103, b"hidden"))  # still "transmitted": vcan just has no one else to see it
    other.send(sentinel())

    assert ids(recv_n(listener, 1)) == [SENTINEL_ID]
    # No own echo either: CAN_RAW_RECV_OWN_MSGS only works on top of local loopback.
    assert ids(recv_n(quiet, 1)) == [SENTINEL_ID]
    assert not pending(listener) and not pending(quiet)


def test_kernel_filters_wake_the_process_only_for_its_ids(socketcan_bus, vcan_channel):
    filters = [
        {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},
        {"can_id": SENTINEL_ID, "can_mask": 0x7FF, "extended": False},
    ]
    filtered = socketcan_bus(vcan_channel, can_filters=filters)
    everything = socketcan_bus(vcan_channel)
    tx = socketcan_bus(vcan_channel)

    frames = [std(0x200 + i, bytes([i])) for i in range(100)]
    for position, k in zip((10, 50, 90), range(3), strict=True):
        frames.insert(position, std(0x123, bytes([0xA0 + k])))
    for msg in frames:
        tx.send(msg)
    tx.send(sentinel())

    got = recv_n(filtered, 4)
    assert ids(got) == [0x123, 0x123, 0x123, SENTINEL_ID]
    assert [bytes(m.data) for m in got[:3]] == [b"\xa0", b"\xa1", b"\xa2"]
    # Nothing else was queued on the filtered socket: the kernel dropped the other 100 frames
    # before they reached it (python-can's software filter was not involved).
    assert not pending(filtered)

    # ...while they really were on the bus.
    assert len(recv_n(everything, len(frames) + 1)) == 104
    assert not pending(everything)


def test_can_fd_frames_round_trip_on_an_fd_interface(socketcan_bus, vcan_channel):
    tx = socketcan_bus(vcan_channel, fd=True)
    rx = socketcan_bus(vcan_channel, fd=True)
    classical_only_socket = socketcan_bus(vcan_channel)  # fd=False on an FD-capable interface

    payload = bytes(range(64))
    tx.send(
        can.Message(
            arbitration_id=0x1F0,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=payload,
        )
    )
    tx.send(
        can.Message(
            arbitration_id=0x1F1,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=False,
            error_state_indicator=True,
            data=b"x" * 13,
        )
    )
    tx.send(sentinel())

    big, odd, end = recv_n(rx, 3)
    assert big.is_fd and big.bitrate_switch and not big.error_state_indicator
    assert big.dlc == 64 and bytes(big.data) == payload
    # 13 bytes is not a CAN FD length: python-can pads to the next one (16) with zeros.
    assert odd.is_fd and not odd.bitrate_switch and odd.error_state_indicator
    assert odd.dlc == 16 and bytes(odd.data) == b"x" * 13 + bytes(3)
    assert not end.is_fd and end.arbitration_id == SENTINEL_ID

    # A socket that did not enable FD frames never sees FD frames: silently, not as an error.
    assert ids(recv_n(classical_only_socket, 1)) == [SENTINEL_ID]
    assert not pending(rx) and not pending(classical_only_socket)


def test_fd_frame_on_a_classical_only_interface_is_refused(socketcan_bus, vcan_classical_channel):
    bus = socketcan_bus(vcan_classical_channel, fd=True)  # the socket option alone is accepted
    fd_msg = can.Message(
        arbitration_id=0x1F0, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(64)
    )
    with pytest.raises(can.CanOperationError) as excinfo:
        bus.send(fd_msg)
    assert excinfo.value.error_code == errno.EINVAL
    assert isinstance(excinfo.value.__cause__, OSError)
    assert excinfo.value.__cause__.errno == errno.EINVAL
    assert "Invalid argument" in str(excinfo.value)

    # Even a short FD frame is refused: it is the frame format, not its length.
    with pytest.raises(can.CanOperationError) as short:
        bus.send(can.Message(arbitration_id=0x1F0, is_fd=True, data=b"\x01"))
    assert short.value.error_code == errno.EINVAL

    # The bus is still usable for classical frames afterwards.
    bus.send(std(0x1F2, b"ok"))


def test_fd_frame_from_a_socket_without_fd_enabled_is_refused(socketcan_bus, vcan_channel):
    bus = socketcan_bus(vcan_channel)  # fd=False, although the interface is FD-capable
    with pytest.raises(can.CanOperationError) as excinfo:
        bus.send(can.Message(arbitration_id=0x1F0, is_fd=True, data=bytes(64)))
    assert excinfo.value.error_code == errno.EINVAL


def test_full_tx_queue_raises_enobufs_and_drops_the_frame(socketcan_bus, vcan_txfull_channel):
    listener = socketcan_bus(vcan_txfull_channel)
    tx = socketcan_bus(vcan_txfull_channel)

    accepted = 0
    error = None
    for n in range(200):  # the queue holds 15 frames at most (setup-ifaces.sh)
        try:
            tx.send(
                can.Message(arbitration_id=0x300, is_extended_id=False, data=n.to_bytes(2, "big"))
            )
        except can.CanOperationError as exc:
            error = exc
            break
        accepted += 1
    assert error is not None, "200 frames went into a 160-byte queue without ENOBUFS"
    assert error.error_code == errno.ENOBUFS
    assert isinstance(error.__cause__, OSError) and error.__cause__.errno == errno.ENOBUFS
    assert "No buffer space available" in str(error)
    assert accepted <= 20  # earlier tests or runs may have left the queue partly full

    # No retry inside python-can: with a timeout, send still fails at once (the socket is
    # writable, the queue behind it is not), and it keeps failing while the queue is full.
    with pytest.raises(can.CanOperationError) as again:
        tx.send(
            can.Message(arbitration_id=0x300, is_extended_id=False, data=b"\xff\xff"), timeout=5.0
        )
    assert again.value.error_code == errno.ENOBUFS

    # Local listeners saw exactly the frames that were accepted, in order: a refused frame is
    # not looped back (vcan has no echo of its own; the CAN core loops back only on success).
    got = recv_n(listener, accepted)
    assert [int.from_bytes(m.data, "big") for m in got] == list(range(accepted))
    assert not pending(listener)


def test_full_socket_send_buffer_raises_transmit_buffer_full(socketcan_bus, vcan_stalled_channel):
    tx = socketcan_bus(vcan_stalled_channel)
    # Smallest send buffer the kernel allows (it rounds up to about 4.5 kB): a few frames
    # sitting in the stalled qdisc are enough to fill it.
    tx.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 0)

    accepted = 0
    error = None
    for _ in range(2000):
        try:
            tx.send(std(0x310, b"\x00" * 8))
        except can.CanOperationError as exc:
            error = exc
            break
        accepted += 1
    assert error is not None, "2000 frames fitted into the smallest socket send buffer"
    assert 0 < accepted < 2000
    # Not an errno: python-can's select() found the socket not writable and gave up.
    assert error.error_code is None
    assert str(error).startswith("Transmit buffer full")

    # With a timeout python-can waits that long for writability, then gives up the same way.
    with pytest.raises(can.CanOperationError) as waited:
        tx.send(std(0x310, b"\x01"), timeout=0.05)
    assert waited.value.error_code is None

    # The limit is per socket: a fresh socket on the same interface can still send.
    fresh = socketcan_bus(vcan_stalled_channel)
    fresh.send(std(0x311, b"fresh"))


def test_send_on_an_interface_that_is_down_raises_enetdown(socketcan_bus, vcan_down_channel):
    bus = socketcan_bus(vcan_down_channel)  # binding to a down interface works
    with pytest.raises(can.CanOperationError) as excinfo:
        bus.send(std(0x320, b"down"))
    assert excinfo.value.error_code == errno.ENETDOWN


def test_leak_watch_reports_unclosed_buses_and_running_threads(vcan_channel):
    """The autouse leak check itself: it must catch both kinds of leak (and clean up buses)."""
    import threading

    watch = LeakWatch()
    leaked_bus = can.Bus(interface="socketcan", channel=vcan_channel)
    closed_bus = can.Bus(interface="socketcan", channel=vcan_channel)
    closed_bus.shutdown()
    release = threading.Event()
    thread = threading.Thread(target=release.wait, name="leaky-thread", daemon=True)
    thread.start()
    try:
        problems = watch.problems(thread_grace=0.05)
    finally:
        release.set()
        thread.join()
    assert len(problems) == 2, problems
    assert problems[0].startswith("1 python-can bus(es) not shut down: SocketcanBus(")
    assert vcan_channel in problems[0]
    assert problems[1] == "1 thread(s) still running: leaky-thread (daemon=True)"
    assert leaked_bus._is_shutdown  # the watch shut it down

    assert LeakWatch().problems(thread_grace=0.05) == []
