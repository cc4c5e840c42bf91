"""Helpers for the SocketCAN tier (tests/socketcan): interface names, waits, leak tracking."""

from __future__ import annotations

import functools
import os
import select
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

CAN_MTU = 16
CANFD_MTU = 72

#: How long a test waits for a frame that must arrive. Only a failing test ever waits this
#: long, so it is generous: Python in the emulated guest is about 13x slower than on the host.
RECV_TIMEOUT = 10.0 if os.environ.get("STEWART_SOCKETCAN_IN_VM") else 2.0

#: Grace for a thread a test stopped to actually finish before it counts as leaked.
THREAD_JOIN_GRACE = 10.0 if os.environ.get("STEWART_SOCKETCAN_IN_VM") else 2.0


@dataclass(frozen=True)
class VcanInterfaces:
    fd: str
    classical: str
    txfull: str
    stalled: str
    down: str


def interfaces_from_env() -> VcanInterfaces:
    env = os.environ.get
    return VcanInterfaces(
        fd=env("STEWART_VCAN", "vcan0"),
        classical=env("STEWART_VCAN_CLASSICAL", "vcan1"),
        txfull=env("STEWART_VCAN_TXFULL", "vcan2"),
        stalled=env("STEWART_VCAN_STALLED", "vcan3"),
        down=env("STEWART_VCAN_DOWN", "vcan4"),
    )


def socketcan_problems(ifaces: VcanInterfaces) -> list[str]:
    """Everything that keeps this tier from running for real, as readable sentences."""
    if not hasattr(socket, "AF_CAN"):
        return ["this Python has no socket.AF_CAN"]
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as err:
        return [f"cannot open an AF_CAN raw socket ({err}): this kernel has no SocketCAN"]
    problems = []
    wanted = [
        (ifaces.fd, CANFD_MTU, True),
        (ifaces.classical, CAN_MTU, True),
        (ifaces.txfull, CANFD_MTU, True),
        (ifaces.stalled, CANFD_MTU, True),
        (ifaces.down, CANFD_MTU, False),
    ]
    for name, mtu, up in wanted:
        sys_dir = Path("/sys/class/net") / name
        if not sys_dir.exists():
            problems.append(f"interface {name} does not exist")
            continue
        have_mtu = int((sys_dir / "mtu").read_text())
        if have_mtu != mtu:
            problems.append(f"interface {name} has MTU {have_mtu}, expected {mtu}")
        is_up = bool(int((sys_dir / "flags").read_text(), 16) & 0x1)  # IFF_UP
        if is_up != up:
            problems.append(
                f"interface {name} is {'up' if is_up else 'down'}, expected "
                f"{'up' if up else 'down'}"
            )
    return problems


# --- leak detection -------------------------------------------------------------------------


def _bus_registry() -> list[can.BusABC]:
    """Every python-can bus constructed in this process since the tracker was installed.

    Every bus runs ``BusABC.__init__`` (subclasses call ``super().__init__()``), so wrapping it
    sees each one, whoever creates it: a test, a fixture or the code under test. The registry
    lives on the wrapper so a second import of this module shares it instead of wrapping twice.
    """
    init = can.BusABC.__init__
    registry = getattr(init, "__stewart_registry__", None)
    if registry is None:
        registry = []
        original = init

        @functools.wraps(original)
        def tracked_init(self: can.BusABC, *args: Any, **kwargs: Any) -> None:
            registry.append(self)
            original(self, *args, **kwargs)

        tracked_init.__stewart_registry__ = registry  # type: ignore[attr-defined]
        can.BusABC.__init__ = tracked_init  # type: ignore[method-assign]
    return registry


_bus_registry()


class LeakWatch:
    """Snapshot of open buses and live threads; :meth:`problems` reports what was added since."""

    def __init__(self) -> None:
        self._registry = _bus_registry()
        self._first_bus = len(self._registry)
        self._threads_before = set(threading.enumerate())

    def problems(self, thread_grace: float) -> list[str]:
        """Leaks since the snapshot, as sentences. Leaked buses are shut down on the way."""
        new_buses = self._registry[self._first_bus :]
        del self._registry[self._first_bus :]  # don't keep closed buses alive across tests
        leaked_buses = [bus for bus in new_buses if not getattr(bus, "_is_shutdown", True)]
        for bus in leaked_buses:
            bus.shutdown()

        deadline = time.monotonic() + thread_grace
        leaked_threads = []
        for thread in threading.enumerate():
            if thread in self._threads_before or thread is threading.current_thread():
                continue
            thread.join(max(0.0, deadline - time.monotonic()))
            if thread.is_alive():
                leaked_threads.append(thread)

        problems = []
        if leaked_buses:
            problems.append(
                f"{len(leaked_buses)} python-can bus(es) not shut down: "
                + ", ".join(f"{type(b).__name__}({b.channel_info})" for b in leaked_buses)
            )
        if leaked_threads:
            problems.append(
                f"{len(leaked_threads)} thread(s) still running: "
                + ", ".join(f"{t.name} (daemon={t.daemon})" for t in leaked_threads)
            )
        return problems


# --- receiving without depending on wall-clock timing ----------------------------------------


def recv_n(bus: can.BusABC, n: int, timeout: float = RECV_TIMEOUT) -> list[can.Message]:
    """The next ``n`` frames on ``bus``; fails if any takes longer than ``timeout`` to come."""
    got: list[can.Message] = []
    for _ in range(n):
        msg = bus.recv(timeout)
        assert msg is not None, f"expected {n} frames on {bus.channel_info}, got {len(got)}"
        got.append(msg)
    return got


def pending(bus: can.BusABC) -> bool:
    """True when the kernel holds a received frame for this bus's socket (no waiting)."""
    readable, _, _ = select.select([bus.fileno()], [], [], 0)
    return bool(readable)


def ids(messages: Iterable[can.Message]) -> list[int]:
    return [m.arbitration_id for m in messages]
