"""An in-process bus for lock-step runs: python-can's virtual bus without its queues and locks.

A lock-step run (:func:`hil.runs.lockstep.run_lockstep`) is one thread: the master sends SYNC,
every participant drains its receive queue, and the next SYNC waits until the bus is quiet.
python-can's ``virtual`` bus serves threads too: each frame goes through a ``queue.Queue``
(a lock and a condition per put and per get), :meth:`can.BusABC.recv`'s filter and logging
wrapper, and a copy made through ``Message.__copy__``'s keyword arguments. Those are about half
of a lock-step run's time (``make bench-loop``). :class:`LockstepBus` delivers the same frames
in the same order with a ``collections.deque`` per receiver, and is what
``BusConfig("lockstep")`` opens (:meth:`hil.runs.bus_config.BusConfig.open`).

Semantics, as :class:`hil.runs.bus_config.OrderedVirtualBus` (python-can's virtual bus with
``preserve_timestamps=True`` and one global order of frames):

* buses opened on the same channel name in one process share the bus; a frame sent is
  appended, inside :meth:`send`, to every other receiver's queue in the order the receivers
  were opened, and to the sender's own queue if it was opened with ``receive_own_messages``;
* each receiver gets its own copy (a fresh ``can.Message`` whose payload is a fresh
  ``bytearray``), stamped with the sender's time stamp (the simulated clock), ``channel`` the
  channel name and ``is_rx`` False for the sender's own copy, True for the others;
* receive filters (``can_filters``) are applied as :class:`can.BusABC` does it, in software;
  a frame that does not match is skipped and the next one is looked at (``recv(timeout=0)``
  returns None only when no matching frame waits);
* ``recv`` with a timeout waits for a frame sent from another thread (a condition variable,
  touched only while someone waits), so the bus is correct with threads; sends are ordered by
  one lock per process, as :class:`~hil.runs.bus_config.OrderedVirtualBus` orders them.

It refuses wall-clock time stamps: it exists for the simulated clock (realtime runs use
python-can's virtual bus, which stamps frames with ``time.time()``). Nothing crosses processes.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import can

INTERFACE = "lockstep"
_channels: dict[str, list[LockstepBus]] = {}
_channels_lock = threading.Lock()
_send_lock = threading.Lock()
_new_message = can.Message.__new__
_Message = can.Message


class LockstepBus(can.BusABC):
    """One participant's connection to an in-process lock-step channel (see the module)."""

    def __init__(
        self,
        channel: str,
        *,
        can_filters: Any = None,
        receive_own_messages: bool = False,
        fd: bool = True,
        **kwargs: Any,
    ) -> None:
        self.channel_id = channel
        self.channel_info = f"lock-step bus channel {channel}"
        self.receive_own_messages = receive_own_messages
        self.fd = fd
        self._queue: deque[can.Message] = deque()
        self._waiting = False
        self._ready = threading.Condition(threading.Lock())
        self._open = True
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._unfiltered = self._filters is None
        with _channels_lock, _send_lock:  # not while a send walks the receivers
            self._receivers = _channels.setdefault(channel, [])
            self._receivers.append(self)

    def _check_if_open(self) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Append a copy of ``msg`` to each receiver's queue (see the module for the fields)."""
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        arbitration_id = msg.arbitration_id
        is_extended_id = msg.is_extended_id
        is_remote_frame = msg.is_remote_frame
        is_error_frame = msg.is_error_frame
        dlc = msg.dlc
        data = msg.data
        is_fd = msg.is_fd
        bitrate_switch = msg.bitrate_switch
        error_state_indicator = msg.error_state_indicator
        timestamp = msg.timestamp
        channel = self.channel_id
        with _send_lock:
            for receiver in self._receivers:
                own = receiver is self
                if own and not self.receive_own_messages:
                    continue
                copy = _new_message(_Message)
                copy.timestamp = timestamp
                copy.arbitration_id = arbitration_id
                copy.is_extended_id = is_extended_id
                copy.is_remote_frame = is_remote_frame
                copy.is_error_frame = is_error_frame
                copy.channel = channel
                copy.is_fd = is_fd
                copy.is_rx = not own
                copy.bitrate_switch = bitrate_switch
                copy.error_state_indicator = error_state_indicator
                copy.data = bytearray() if is_remote_frame else bytearray(data)
                copy.dlc = dlc
                receiver._queue.append(copy)
                if receiver._waiting:
                    with receiver._ready:
                        receiver._ready.notify()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame that matches the filters; None if none comes within ``timeout``."""
        queue = self._queue
        if self._unfiltered and queue:  # the lock-step drain: one check and one pop
            return queue.popleft()
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            while queue:
                msg = queue.popleft()
                if self._unfiltered or self._matches_filters(msg):
                    return msg
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None
            with self._ready:
                self._waiting = True
                try:
                    self._ready.wait_for(lambda: bool(queue), left)
                finally:
                    self._waiting = False
            self._check_if_open()

    def set_filters(self, filters: Any = None) -> None:
        super().set_filters(filters)
        self._unfiltered = self._filters is None

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            with _channels_lock, _send_lock:
                self._receivers.remove(self)
                self._queue.clear()  # recv's fast path finds nothing: a closed bus refuses
                if not self._receivers:
                    del _channels[self.channel_id]
