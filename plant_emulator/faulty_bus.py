"""The emulator's bus with a plan's bus faults (:class:`FaultyBus`, a python-can bus around
the emulator's own): ``tx`` faults in ``send()``, ``rx`` faults in ``recv()``, delayed frames
held and released as :mod:`plant_emulator.faults` describes; :func:`copy_message`, since
nothing here mutates a caller's ``can.Message``."""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections import deque
from types import TracebackType
from typing import TYPE_CHECKING

import can

from hil.schema import fail

if TYPE_CHECKING:
    from plant_emulator.faults import FaultPlan


def copy_message(msg: can.Message, timestamp: float | None = None) -> can.Message:
    out = can.Message(
        timestamp=msg.timestamp if timestamp is None else timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=msg.dlc,
        data=bytearray(msg.data),
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )
    return out


class FaultyBus(can.BusABC):
    """A python-can bus around the emulator's bus, applying a plan's bus faults.

    ``tx`` faults act in :meth:`send`, ``rx`` faults in :meth:`recv`; everything else is the
    wrapped bus' (filters are applied to it). The wrapper owns the wrapped bus:
    :meth:`shutdown` (idempotent) closes both. Single-threaded, like the lock-step loop: a
    delayed frame is released by traffic or :meth:`release_due`, never by a timer (see the
    module docstring for exactly when).
    """

    def __init__(
        self, bus: can.BusABC, plan: FaultPlan, period_s: float | None = None, **kwargs: object
    ) -> None:
        self.wrapped = bus
        self.plan = plan
        if period_s is None:
            period_s = plan.period_s
        if not (isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0):
            raise fail("period_s", period_s, "must be a finite number > 0")
        if period_s != plan.period_s:
            raise fail("period_s", period_s, f"differs from the plan's period {plan.period_s}")
        self.period_s = float(period_s)
        self.cycle = -1  # the latest cycle the wrapper has seen
        self._held: list[tuple[int, int, str, can.Message]] = []  # heap: (due, seq, dir, msg)
        self._seq = itertools.count()
        self._ready: deque[can.Message] = deque()
        self.channel_info = f"faulty {bus.channel_info}"
        self._can_protocol = bus.protocol
        super().__init__(channel=bus.channel_info, can_filters=bus.filters, **kwargs)
        plan._attach(self)

    # --- BusABC ----------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the ``tx`` faults (the frame's cycle first releases what is due)."""
        cycle = self.plan.cycle_of(msg)
        self._advance(cycle)
        out = self.plan._apply("tx", msg, cycle)
        if out is None:
            self.wrapped.send(msg, timeout)
            return
        copies, delay = out
        if delay:
            for copy in copies:
                heapq.heappush(self._held, (cycle + delay, next(self._seq), "tx", copy))
            return
        for copy in copies:
            self.wrapped.send(copy, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # A frame that a fault drops or holds does not end the call: the next one is read (a
        # lock-step drain with timeout=0 must not stop while frames wait).
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._ready:
                return self._ready.popleft(), True
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.wrapped.recv(remaining)
            if msg is None:
                return None, True
            cycle = self.plan.cycle_of(msg)
            self._advance(cycle)
            out = self.plan._apply("rx", msg, cycle)
            if out is None:
                if not self._ready:
                    return msg, True
                self._ready.append(msg)
                continue
            copies, delay = out
            if delay:
                for copy in copies:
                    heapq.heappush(self._held, (cycle + delay, next(self._seq), "rx", copy))
            else:
                self._ready.extend(copies)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self.wrapped.set_filters(filters)

    def flush_tx_buffer(self) -> None:
        self.wrapped.flush_tx_buffer()

    @property
    def state(self) -> can.BusState:
        return self.wrapped.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.wrapped.state = new_state

    def fileno(self) -> int:
        return self.wrapped.fileno()

    def shutdown(self) -> None:
        """Close the wrapper and the wrapped bus; frames still held are never sent (logged)."""
        if self._is_shutdown:
            return
        try:
            if self._held:
                self.plan._record(
                    None,
                    max(self.cycle, 0),
                    f"{len(self._held)} delayed frame(s) never released (bus shut down)",
                )
            self._held.clear()
            self._ready.clear()
            self.plan._detach(self)
            super().shutdown()
        finally:
            self.wrapped.shutdown()

    def __enter__(self) -> FaultyBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.shutdown()

    # --- delayed frames --------------------------------------------------------------------
    @property
    def held(self) -> int:
        """Delayed frames not yet released."""
        return len(self._held)

    def release_due(self, cycle: int) -> int:
        """Cycle ``cycle`` has begun: send (tx) or queue for :meth:`recv` (rx) every delayed
        frame due at or before it. Returns how many were released."""
        return self._advance(cycle)

    def _advance(self, cycle: int) -> int:
        if cycle > self.cycle:
            self.cycle = cycle
        now = self.cycle
        released = 0
        while self._held and self._held[0][0] <= now:
            due, _, direction, msg = heapq.heappop(self._held)
            out = copy_message(msg, timestamp=now * self.period_s)  # on the bus now
            name = self.plan._name(msg.arbitration_id)
            late = f"{name} {direction} of cycle {self.plan.cycle_of(msg)}"
            self.plan._record(None, now, f"delayed frame released: {late} (due at cycle {due})")
            released += 1
            if direction == "tx":
                self.wrapped.send(out)
            else:
                self._ready.append(out)
        return released
