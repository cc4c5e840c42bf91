"""hil/bus/kernel_sync.py off SocketCAN: python-can would run a Python thread; refused, nothing
sent.
(The kernel's own task is tested in tests/socketcan/test_kernel_sync.py.)"""

from __future__ import annotations

import uuid

import can
import pytest

from hil.bus.kernel_sync import start_kernel_sync
from hil.errors import KernelSyncError
from hil.node.transmit import GuardedBus
from hil.protocol.codec import Protocol

PROTOCOL = Protocol.load()


@pytest.mark.parametrize("guarded", [False, True])
def test_a_virtual_bus_is_refused_and_sends_nothing(guarded: bool) -> None:
    channel = f"ks-{uuid.uuid4().hex}"
    with (
        can.Bus(interface="virtual", channel=channel, fd=True) as bus,
        can.Bus(interface="virtual", channel=channel, fd=True) as listener,
    ):
        target = GuardedBus(bus) if guarded else bus
        with pytest.raises(KernelSyncError) as info:
            start_kernel_sync(target, PROTOCOL, True, 0.001)
        text = str(info.value)
        assert "interface VirtualBus" in text and channel in text
        assert "not the SocketCAN broadcast manager's CyclicSendTask" in text
        assert "interface='socketcan'" in text  # the fix
        bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        first = listener.recv(timeout=5.0)
        assert first is not None and first.arbitration_id == 0x7FF  # no SYNC before it
        assert bus._periodic_tasks == []  # nothing left for shutdown to stop


@pytest.mark.parametrize("period_s", [0.0, -1.0, float("nan"), float("inf"), 1e-7, "1"])
def test_a_bad_period_is_refused(period_s: object) -> None:
    with (
        can.Bus(interface="virtual", channel=f"ks-{uuid.uuid4().hex}") as bus,
        pytest.raises(KernelSyncError, match="period_s"),
    ):
        start_kernel_sync(bus, PROTOCOL, False, period_s)  # type: ignore[arg-type]


def test_a_negative_first_cycle_is_refused() -> None:
    with (
        can.Bus(interface="virtual", channel=f"ks-{uuid.uuid4().hex}") as bus,
        pytest.raises(KernelSyncError, match="first_cycle -1"),
    ):
        start_kernel_sync(bus, PROTOCOL, False, 0.001, first_cycle=-1)
