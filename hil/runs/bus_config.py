"""The bus of a lock-step run: which bus each participant opens, in what order frames go, and
which of them the bus loses.

* :class:`BusConfig`: python-can's conventions (``interface``, ``channel``); :meth:`BusConfig.open`
  is where every command opens every bus (the in-process ones here, any other through
  :func:`hil.bus.opener.open_python_can`).
* :class:`OrderedVirtualBus`: python-can's ``virtual`` bus with one global order of frames;
  ``BusConfig("lockstep")`` opens :class:`hil.bus.lockstep_bus.LockstepBus` instead.
* :class:`FrameDropper`: the seeded frame loss of ``LoopConfig.frame_loss``.
"""

from __future__ import annotations

import copy
import itertools
import os
import queue
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from hil.bus.config import BusOptions
from hil.bus.lockstep_bus import INTERFACE as LOCKSTEP
from hil.bus.lockstep_bus import LockstepBus
from hil.bus.opener import open_python_can, where
from hil.errors import ConfigError

_channel_ids = itertools.count()
IN_PROCESS = frozenset({"virtual", LOCKSTEP, "socketpair"})
"""Interfaces of one machine's processes: a fresh channel name when none is given."""
DELIVERS_IN_SEND = frozenset({"virtual", LOCKSTEP})
"""Buses whose ``send`` has put the frame in every receiver's queue when it returns: in a
lock-step run one drain after a send is the whole exchange (a kernel bus needs a moment)."""


class OrderedVirtualBus(VirtualBus):
    """python-can's virtual bus with one global order of frames, as a real bus has.

    ``VirtualBus.send`` copies a frame into each receiver's queue one after another; two
    threads sending at the same time (the participants of the threaded multi-process tests)
    can interleave there, so that two receivers see the same two frames in different orders
    -- which no CAN bus does. Sending under one lock per process restores a single order."""

    _send_lock = threading.Lock()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """:meth:`VirtualBus.send` with a shallow copy of the frame (and of its payload)
        for each receiver instead of a ``deepcopy``: the same frame for a fifth of the cost
        (about 2 us instead of 11), which a 1 kHz loop pays some twenty times per cycle."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        full = False
        with OrderedVirtualBus._send_lock:
            for bus_queue in self.channel:
                own = bus_queue is self.queue
                if own and not self.receive_own_messages:
                    continue
                msg_copy = copy.copy(msg)
                msg_copy.data = bytearray(msg.data)
                msg_copy.timestamp = timestamp
                msg_copy.channel = self.channel_id
                msg_copy.is_rx = not own
                try:
                    bus_queue.put(msg_copy, block=True, timeout=timeout)
                except queue.Full:
                    full = True
        if full:
            raise can.CanOperationError("Could not send message to one or more recipients")


@dataclass(frozen=True)
class BusConfig:
    """python-can's own conventions: ``interface`` and ``channel`` (None: a fresh virtual one),
    and the rest of python-can's options (:class:`hil.bus.config.BusOptions`, resolved from the
    command line and python-can's configuration by :func:`hil.bus.config.resolve_bus`).

    :meth:`open` is where every command opens every bus: the in-process ones here, any other
    through :func:`hil.bus.opener.open_python_can` (checked first, each failure one line).
    ``"virtual"`` is python-can's virtual bus (:class:`OrderedVirtualBus`), the default;
    ``"lockstep"`` the same frames in the same order through plain deques, for lock-step runs
    in one process (:class:`hil.bus.lockstep_bus.LockstepBus`: about 1.5x faster a run)."""

    interface: str = "virtual"
    channel: str | int | None = None
    options: BusOptions = field(default_factory=BusOptions)

    def open(
        self,
        *,
        fd: bool,
        can_filters: list[dict[str, Any]] | None = None,
        receive_own_messages: bool = False,
        wall_clock: bool = False,
    ) -> can.BusABC:
        """Open one participant's bus. ``wall_clock`` (realtime runs): python-can's virtual
        bus stamps each frame with the wall time it was sent, as a kernel stamps received
        frames; otherwise it keeps the simulated time stamps the nodes set (lock-step)."""
        channel = self.channel
        in_process = self.interface in IN_PROCESS
        if channel is None and not in_process:
            raise ConfigError(
                f"{where(self.interface, channel)}: needs a channel (--channel, e.g. vcan0 or "
                "can0 for socketcan)"
            )
        if channel is None:
            channel = f"stewart-hil-{os.getpid()}-{next(_channel_ids)}"
            object.__setattr__(self, "channel", channel)
        kwargs: dict[str, Any] = {
            "fd": fd or bool(self.options.fd),
            "receive_own_messages": receive_own_messages,
        }
        if self.interface == "virtual":
            kwargs["preserve_timestamps"] = not wall_clock  # simulated: deterministic logs
            # python-can filters a virtual bus in software, inside recv(): a frame that does
            # not match makes recv(timeout=0) return None although more frames wait, which
            # would end a lock-step drain early. Filters only save wake-ups where a kernel
            # applies them (SocketCAN); here every node checks identifiers itself anyway.
            can_filters = None
        if self.interface == "virtual":
            kwargs = {**self.options.as_kwargs(), **kwargs}
            return OrderedVirtualBus(channel=channel, can_filters=can_filters, **kwargs)
        if self.interface == LOCKSTEP:
            if wall_clock:
                raise ConfigError(
                    f"{where(self.interface, channel)}: the lock-step bus keeps the simulated "
                    "clock; a realtime run needs python-can's virtual bus or a kernel bus"
                )
            # unfiltered, as the virtual bus above: every handler sees the same frames
            return LockstepBus(str(channel), **kwargs)
        if self.interface == "socketpair":  # the realtime demo's emulator child process
            from hil.bus.pair_bus import PairBus

            return PairBus(str(channel), can_filters=can_filters, **kwargs)
        # every other interface: checked before and translated on failure (hil.bus.opener);
        # python-can's configuration was resolved into the options already
        kwargs = {**self.options.as_kwargs(), **kwargs, "ignore_config": True}
        return open_python_can(self.interface, channel, can_filters=can_filters, **kwargs)


class FrameDropper:
    """Seeded, deterministic frame loss: frame (cycle, identifier) is lost with ``rate``.

    The decision for a frame is drawn once, when a receiver first sees it, and then holds for
    every receiver (the frame is lost on the bus, not by one node). Lock-step delivers frames in
    a fixed order, so the same seed loses the same frames on every run. The cycle of a frame is
    its simulated time stamp over the period (every node stamps its frames so).
    """

    def __init__(
        self, rate: float, seed: int, period_s: float, exempt: set[int], *, horizon: int = 64
    ) -> None:
        self.rate = rate
        self.period_s = period_s
        self.exempt = frozenset(exempt)
        self._rng = random.Random(seed)
        self._decided: dict[tuple[int, int], bool] = {}
        self.dropped: Counter[int] = Counter()
        # decisions older than ``horizon`` cycles are forgotten (bounded memory): no receiver
        # sees a frame that late (the caller adds the longest delay a fault plan holds one)
        self.horizon = horizon
        self._pruned_at = 0

    def drops(self, msg: can.Message) -> bool:
        fid = msg.arbitration_id
        if fid in self.exempt:
            return False
        cycle = round(msg.timestamp / self.period_s)
        key = (cycle, fid)
        lost = self._decided.get(key)
        if lost is None:
            lost = self._decided[key] = self._rng.random() < self.rate
            if lost:
                self.dropped[fid] += 1
            if cycle - self._pruned_at > self.horizon:
                self._prune(cycle - self.horizon)
        return lost

    @property
    def decisions_kept(self) -> int:
        """Frames whose decision is still held (at most about ``horizon`` cycles' worth)."""
        return len(self._decided)

    def _prune(self, oldest: int) -> None:
        self._decided = {k: v for k, v in self._decided.items() if k[0] >= oldest}
        self._pruned_at = oldest + self.horizon
