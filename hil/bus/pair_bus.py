"""A python-can bus between two processes of one machine: one end of a Unix socket pair.

python-can's ``virtual`` bus does not cross processes, and its UDP multicast interface leaves the
loopback range; SocketCAN vcan needs a kernel with CAN. The realtime demo's emulator child
process (:func:`hil.runs.realtime_run.run_realtime` with ``emulator="process"``) talks to the
controller over a ``socketpair(AF_UNIX, SOCK_SEQPACKET)``: one datagram per frame (time stamp,
identifier, flags, payload), message boundaries kept by the kernel, nothing leaves the machine.

Semantics as python-can's virtual bus opened with wall-clock time stamps: a frame is stamped
with ``time.time()`` when it is sent and received with that stamp; ``receive_own_messages``
returns the process's own frames too (``is_rx`` False); receive filters are applied in
software by :class:`can.BusABC`. When the other process has closed its end, the bus is quiet:
``recv`` times out, and a frame sent is heard by nobody (counted in ``unheard``), as on a vcan
whose other nodes have gone. The socket is handed to :meth:`BusConfig.open
<hil.runs.lockstep.BusConfig.open>` through :func:`register` under a channel name (interface
``"socketpair"``).
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections import deque
from typing import Any

import can

from hil.protocol.frame_bytes import frame_flags, frame_from

_HEAD = struct.Struct("<dIB")  # time stamp, identifier, flags; the payload follows
_PAIRS: dict[str, socket.socket] = {}


def socket_pair() -> tuple[socket.socket, socket.socket]:
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


def register(channel: str, sock: socket.socket) -> None:
    """Make ``sock`` the bus of ``BusConfig("socketpair", channel)`` in this process."""
    _PAIRS[channel] = sock


class PairBus(can.BusABC):
    """One process's end of a socket pair as a python-can bus."""

    def __init__(
        self,
        channel: str,
        *,
        fd: bool = True,
        receive_own_messages: bool = False,
        can_filters: Any = None,
        **kwargs: Any,
    ) -> None:
        try:
            self._sock = _PAIRS.pop(channel)
        except KeyError:
            raise can.CanInterfaceNotImplementedError(
                f"socketpair channel {channel!r}: no socket registered in this process"
            ) from None
        self._own: deque[can.Message] | None = deque() if receive_own_messages else None
        self.peer_gone = False  # the other end closed: the bus is quiet from then on
        self.unheard = 0  # frames sent after the other end left
        self.channel_info = f"socketpair {channel}"
        self._channel = channel
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        stamp = time.time()
        flags = frame_flags(msg)
        try:
            self._sock.send(_HEAD.pack(stamp, msg.arbitration_id, flags) + bytes(msg.data))
        except (BrokenPipeError, ConnectionResetError):
            self.unheard += 1  # the other end has left the bus: nobody hears the frame
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from exc
        if self._own is not None:
            own = frame_from(
                stamp,
                msg.arbitration_id,
                flags,
                bytearray(msg.data),
                is_rx=False,
                channel=self._channel,
            )
            self._own.append(own)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._own:
            return self._own.popleft(), False
        if self.peer_gone:  # a bus nobody else is on any more: quiet
            time.sleep(timeout if timeout is not None else 0.1)
            return None, False
        if timeout is None or timeout > 0:
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return None, False
        try:
            data = self._sock.recv(256, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None, False
        except ConnectionResetError:
            data = b""
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from exc
        if not data:
            self.peer_gone = True
            return None, False
        stamp, fid, flags = _HEAD.unpack_from(data)
        msg = frame_from(stamp, fid, flags, data[_HEAD.size :], is_rx=True, channel=self._channel)
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
