"""The SYNC from the kernel: the master hands its SYNC to SocketCAN's broadcast manager (BCM).

The SYNC carries CiA 301's counter 1..240 (:mod:`hil.protocol.sync`), so the whole SYNC stream
is a cycle of 240 precomputed frames. :func:`start_kernel_sync` gives them to the kernel with
python-can's ``send_periodic`` (one ``TX_SETUP`` with 240 frames; the BCM holds at most 256):
the kernel's hrtimer then sends SYNC k at ``t0 + k * period_s``, frame ``k mod 240`` of the
sequence, whatever the Python process is doing. The master receives its own SYNCs back on
another socket and starts each cycle on one (:class:`hil.protocol.sync.CycleUnwrapper` gives
the cycle number).

python-can silently falls back to a Python thread for a cyclic task on any bus but SocketCAN
(and on SocketCAN when a ``modifier_callback`` is given): that would be a SYNC with Python's
jitter under a name that promises the kernel's timing. So the task's type is checked
(``can.interfaces.socketcan.CyclicSendTask``, the BCM task) and anything else is refused with
a :class:`~hil.errors.KernelSyncError` naming the interface and the fix, before a frame is
sent (the task is created with ``autostart=False`` and started only once checked).

Frames sent by the kernel do not pass through :class:`hil.node.transmit.GuardedBus` (no transmit
policy, no recording tap): record them from the receiving socket.
"""

from __future__ import annotations

import contextlib
import math
from types import TracebackType

import can
from can.interfaces.socketcan import CyclicSendTask

from hil.errors import KernelSyncError
from hil.node.transmit import GuardedBus
from hil.protocol.codec import Protocol
from hil.protocol.sync import SYNC_COUNTER_OVERFLOW, sync_sequence

BCM_MAX_FRAMES = 256
"""The kernel's broadcast manager cycles through at most this many frames per task."""


def _describe(bus: can.BusABC) -> str:
    return f"interface {type(bus).__name__} ({getattr(bus, 'channel_info', '?')})"


class KernelSync:
    """A running BCM task sending the SYNC sequence; :meth:`stop` ends it (idempotent), also as
    a context manager. ``task`` is python-can's ``CyclicSendTask``; the kernel sends the SYNC
    of cycle ``first_cycle`` first, then one per ``period_s``."""

    def __init__(
        self,
        bus: can.BusABC,
        task: CyclicSendTask,
        first_cycle: int,
        period_s: float,
        where: str,
    ) -> None:
        self.bus = bus
        self.task = task
        self.first_cycle = first_cycle
        self.period_s = period_s
        self.where = where
        self.stopped = False

    def stop(self) -> None:
        """Delete the kernel task (TX_DELETE): no SYNC after this. Safe to call twice."""
        if self.stopped:
            return
        self.stopped = True
        if getattr(self.bus, "_is_shutdown", False):
            return  # the bus's shutdown stopped its periodic tasks (and closed the BCM socket)
        try:
            self.task.stop()
        except (OSError, can.CanError) as exc:
            raise KernelSyncError(f"stopping the kernel SYNC on {self.where}: {exc}") from exc

    def __enter__(self) -> KernelSync:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def start_kernel_sync(
    bus: can.BusABC | GuardedBus,
    protocol: Protocol,
    fd: bool,
    period_s: float,
    *,
    first_cycle: int = 0,
) -> KernelSync:
    """Start the kernel's SYNC on ``bus`` (SocketCAN): SYNC_FD if ``fd`` else SYNC, one every
    ``period_s``, beginning with the SYNC of cycle ``first_cycle``; returns the running task.

    Raises :class:`~hil.errors.KernelSyncError` for a bus that is not SocketCAN (python-can
    would run a Python thread instead: refused, nothing sent), a bad period, or a kernel that
    refuses the task (e.g. an FD sequence on a classical-only interface).
    """
    raw = bus.bus if isinstance(bus, GuardedBus) else bus
    where = _describe(raw)
    if isinstance(period_s, bool) or not isinstance(period_s, int | float):
        raise KernelSyncError(f"kernel SYNC on {where}: period_s {period_s!r} is not a number")
    if not math.isfinite(period_s) or period_s < 1e-6:
        raise KernelSyncError(
            f"kernel SYNC on {where}: period_s {period_s!r} must be finite and >= 1e-06 s "
            "(the BCM timer's resolution)"
        )
    if isinstance(first_cycle, bool) or not isinstance(first_cycle, int) or first_cycle < 0:
        raise KernelSyncError(f"kernel SYNC on {where}: first_cycle {first_cycle!r} must be >= 0")
    frames = sync_sequence(protocol, fd)
    if len(frames) != SYNC_COUNTER_OVERFLOW or len(frames) > BCM_MAX_FRAMES:
        raise KernelSyncError(
            f"kernel SYNC on {where}: {len(frames)} SYNC frames, the BCM takes at most "
            f"{BCM_MAX_FRAMES}"
        )
    start = first_cycle % SYNC_COUNTER_OVERFLOW
    frames = frames[start:] + frames[:start]  # the kernel sends frames[0] first
    try:
        task = raw.send_periodic(frames, period_s, autostart=False)
    except (OSError, can.CanError, ValueError) as exc:
        raise KernelSyncError(f"kernel SYNC on {where}: the bus refused the task: {exc}") from exc
    if not isinstance(task, CyclicSendTask):
        with contextlib.suppress(Exception):  # never started (autostart=False): nothing sent
            task.stop()
        raise KernelSyncError(
            f"kernel SYNC on {where}: python-can gave a {type(task).__name__}, not the SocketCAN "
            "broadcast manager's CyclicSendTask (it falls back to a Python thread on any "
            "interface but socketcan): open the bus with interface='socketcan' on a CAN or vcan "
            "device, or send the SYNC from the realtime loop instead"
        )
    try:
        task.start()  # TX_SETUP: the kernel owns the timing from here
    except (OSError, can.CanError) as exc:
        with contextlib.suppress(OSError, can.CanError):  # no kernel task to delete
            task.stop()  # (and off the bus's list of periodic tasks)
        hint = " (an FD sequence needs an FD interface: ip link set DEV mtu 72)" if fd else ""
        raise KernelSyncError(
            f"kernel SYNC on {where}: the kernel refused the BCM task: {exc}{hint}"
        ) from exc
    return KernelSync(raw, task, first_cycle, float(period_s), where)
