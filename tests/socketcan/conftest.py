"""Fixtures for the SocketCAN tier: tests that need a kernel with real vcan interfaces.

Run with ``tools/vcan/run-tier.sh``, which sets up the interfaces (natively, or inside a QEMU
microVM when this machine's kernel has no SocketCAN) and refuses to count a skip. Here, a
missing AF_CAN or a missing/misconfigured interface *fails* every test: it never skips.

Interfaces (names from the environment, defaults in brackets; see tools/vcan/setup-ifaces.sh):

* ``STEWART_VCAN`` [vcan0]: FD-capable (MTU 72).
* ``STEWART_VCAN_CLASSICAL`` [vcan1]: classical CAN only (MTU 16).
* ``STEWART_VCAN_TXFULL`` [vcan2]: a tbf qdisc with a 160-byte queue drains at 1 byte/s, so
  sends soon fail with ENOBUFS, the way a real controller's full TX queue does.
* ``STEWART_VCAN_STALLED`` [vcan3]: a tbf qdisc with a huge queue: frames pile up until the
  sending socket's own send buffer is full.
* ``STEWART_VCAN_DOWN`` [vcan4]: exists but is down.

Every test is also checked for leaks: a python-can bus it opened and did not shut down, or a
thread it started that is still alive, fails it (reported as an error at teardown).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from tests.socketcan.support import (
    THREAD_JOIN_GRACE,
    LeakWatch,
    VcanInterfaces,
    interfaces_from_env,
    socketcan_problems,
)


@pytest.fixture(scope="session")
def vcan_interfaces() -> VcanInterfaces:
    return interfaces_from_env()


@pytest.fixture(scope="session", autouse=True)
def _require_socketcan(vcan_interfaces: VcanInterfaces) -> None:
    """Fail (never skip) the whole tier when real SocketCAN is not there."""
    problems = socketcan_problems(vcan_interfaces)
    if problems:
        pytest.fail(
            "SocketCAN tier cannot run: "
            + "; ".join(problems)
            + ". Run it with tools/vcan/run-tier.sh (it sets up the vcan interfaces, in a "
            "QEMU microVM if this kernel has no vcan).",
            pytrace=False,
        )


@pytest.fixture
def vcan_channel(vcan_interfaces: VcanInterfaces) -> str:
    """Name of an FD-capable (MTU 72) vcan interface."""
    return vcan_interfaces.fd


@pytest.fixture
def vcan_classical_channel(vcan_interfaces: VcanInterfaces) -> str:
    """Name of a classical-only (MTU 16) vcan interface: CAN FD frames are refused on it."""
    return vcan_interfaces.classical


@pytest.fixture
def vcan_txfull_channel(vcan_interfaces: VcanInterfaces) -> str:
    """An FD-capable vcan whose TX queue fills after about 15 frames: then sends get ENOBUFS."""
    return vcan_interfaces.txfull


@pytest.fixture
def vcan_stalled_channel(vcan_interfaces: VcanInterfaces) -> str:
    """An FD-capable vcan that (nearly) never drains: the sending socket's buffer fills up."""
    return vcan_interfaces.stalled


@pytest.fixture
def vcan_down_channel(vcan_interfaces: VcanInterfaces) -> str:
    """A vcan interface that exists but is administratively down."""
    return vcan_interfaces.down


@pytest.fixture
def socketcan_bus() -> Iterator[Callable[..., can.BusABC]]:
    """Factory: ``socketcan_bus(channel, **kwargs)`` opens a socketcan bus shut down at teardown."""
    opened: list[can.BusABC] = []

    def make(channel: str, **kwargs: Any) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=channel, **kwargs)
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


@pytest.fixture(autouse=True)
def _no_leaked_buses_or_threads() -> Iterator[None]:
    """Fail a test that leaves a python-can bus open or a thread running.

    Autouse fixtures are set up first and torn down last, so the test's own fixtures (which
    may legitimately own a bus or a thread) are already finalised when this looks.
    """
    watch = LeakWatch()
    yield
    problems = watch.problems(THREAD_JOIN_GRACE)
    if problems:
        pytest.fail("leak: " + "; ".join(problems), pytrace=False)
