"""Opening a bus (hil/bus/opener.py through BusConfig.open): each way it fails is one ConfigError
line naming the interface, the channel and the fix.

This machine's kernel has no SocketCAN (socket(AF_CAN) fails with errno 97), so the conditions
that need one are made with a fake sysfs tree (``hil.bus.opener.SYSFS_ROOT``) and with python-can's
``can.Bus`` replaced by a stand-in that raises what the kernel or a driver raises."""

from __future__ import annotations

import errno
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

import hil.bus.opener as bus_module
from hil.bus.opener import check_socketcan_device, socketcan_kernel_problem
from hil.errors import ConfigError
from hil.runs.lockstep import BusConfig, LoopConfig, run_lockstep
from hil.runs.processes import serve_emulator

IFF_UP_RUNNING = "0x40c1"  # up, running, noarp (what a vcan reports)
DOWN = "0x80"


def _device(
    net: Path, name: str, *, kind: int = 280, mtu: int = 72, flags: str = IFF_UP_RUNNING
) -> None:
    (net / name).mkdir(parents=True)
    (net / name / "type").write_text(f"{kind}\n", encoding="ascii")
    (net / name / "mtu").write_text(f"{mtu}\n", encoding="ascii")
    (net / name / "flags").write_text(f"{flags}\n", encoding="ascii")


@pytest.fixture
def sysfs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """vcan0 (FD, up), vcan1 (classical MTU 16), vcan4 (down), eth0 (not CAN)."""
    net = tmp_path / "class" / "net"
    _device(net, "vcan0")
    _device(net, "vcan1", mtu=16)
    _device(net, "vcan4", flags=DOWN)
    _device(net, "eth0", kind=1, mtu=1500)
    monkeypatch.setattr(bus_module, "SYSFS_ROOT", tmp_path)
    return tmp_path


def raising(exc: BaseException) -> Callable[..., Any]:
    def bus(**kwargs: Any) -> Any:
        raise exc

    return bus


def refusal(config: BusConfig, *, fd: bool = True) -> str:
    """The one-line refusal of opening ``config``."""
    with pytest.raises(ConfigError) as info:
        config.open(fd=fd)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"bus: interface {config.interface!r} channel {config.channel!r}: ")
    return text


def test_an_unknown_interface_name(sysfs: Path) -> None:
    text = refusal(BusConfig("socketcna", "vcan0"))
    assert "python-can has no interface 'socketcna'" in text and "'socketcan'" in text


def test_a_known_interface_whose_driver_is_missing(
    sysfs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = can.CanInterfaceNotImplementedError("The serial module is not installed")
    monkeypatch.setattr(can, "Bus", raising(missing))
    text = refusal(BusConfig("slcan", "/dev/ttyACM0"))
    assert "cannot load this interface (The serial module is not installed)" in text
    assert "install the driver" in text


def test_a_missing_device_names_the_fix(sysfs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bus_module, "socketcan_kernel_problem", lambda: None)
    text = refusal(BusConfig("socketcan", "vcan9"))
    assert "there is no network device 'vcan9' on this machine" in text
    assert "sudo ip link add dev vcan9 type vcan && sudo ip link set vcan9 mtu 72 up" in text


def test_a_device_that_is_not_can(sysfs: Path) -> None:
    assert "is not a CAN device (type 1, CAN is 280)" in refusal(BusConfig("socketcan", "eth0"))


def test_a_device_that_is_down(sysfs: Path) -> None:
    assert "the device is down: sudo ip link set up vcan4" in refusal(
        BusConfig("socketcan", "vcan4")
    )


def test_an_fd_profile_on_a_classical_only_device(
    sysfs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    text = refusal(BusConfig("socketcan", "vcan1"), fd=True)
    assert "MTU 16 (classical CAN only)" in text and "needs MTU 72" in text
    assert "sudo ip link set vcan1 mtu 72" in text
    opened: list[dict[str, Any]] = []
    monkeypatch.setattr(can, "Bus", lambda **kwargs: opened.append(kwargs))
    BusConfig("socketcan", "vcan1").open(fd=False)  # a classical profile fits MTU 16
    BusConfig("socketcan", "vcan0").open(fd=True)
    assert [(o["channel"], o["fd"]) for o in opened] == [("vcan1", False), ("vcan0", True)]


@pytest.mark.parametrize("code", [errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT])
def test_a_kernel_without_socketcan(
    sysfs: Path, monkeypatch: pytest.MonkeyPatch, code: int
) -> None:
    # what python-can's SocketcanBus raises when socket(AF_CAN) fails: the OSError itself
    monkeypatch.setattr(can, "Bus", raising(OSError(code, "Address family not supported")))
    text = refusal(BusConfig("socketcan", "vcan0"))
    assert "this kernel has no SocketCAN (socket(AF_CAN) fails: " in text
    assert f"errno {code}" in text and "sudo modprobe can_raw" in text


def test_the_kernel_check_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    import socket

    def no_af_can(*args: Any) -> Any:
        raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")

    monkeypatch.setattr(socket, "socket", no_af_can)
    problem = socketcan_kernel_problem()
    assert problem is not None and "errno 97" in problem and "modprobe can_raw" in problem


@pytest.mark.parametrize("code", [errno.EPERM, errno.EACCES])
def test_a_permission_problem(sysfs: Path, monkeypatch: pytest.MonkeyPatch, code: int) -> None:
    monkeypatch.setattr(can, "Bus", raising(OSError(code, "Permission denied")))
    text = refusal(BusConfig("socketcan", "vcan0"))
    assert "permission denied (" in text and f"errno {code}" in text and "dialout" in text


def test_a_device_gone_between_the_check_and_the_bind(
    sysfs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(can, "Bus", raising(OSError(errno.ENODEV, "No such device")))
    assert "there is no such device (No such device)" in refusal(BusConfig("socketcan", "vcan0"))


def test_a_driver_error_wrapped_by_python_can(sysfs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """python-can keeps the errno as error_code of its own exception."""
    wrapped = can.CanInitializationError("open failed", error_code=errno.EACCES)
    monkeypatch.setattr(can, "Bus", raising(wrapped))
    assert "permission denied" in refusal(BusConfig("pcan", "PCAN_USBBUS1"))
    other = can.CanInitializationError("no PCAN device found")
    monkeypatch.setattr(can, "Bus", raising(other))
    text = refusal(BusConfig("pcan", "PCAN_USBBUS1"))
    assert "cannot be opened (CanInitializationError: no PCAN device found)" in text


def test_a_bus_other_than_virtual_needs_a_channel() -> None:
    text = refusal(BusConfig("socketcan", None))
    assert "needs a channel (--channel, e.g. vcan0" in text


def test_check_before_opening_says_nothing_without_sysfs(tmp_path: Path) -> None:
    check_socketcan_device("vcan0", fd=True, sysfs_root=tmp_path / "none")  # not Linux: no word


def test_every_participant_opens_through_the_helper(sysfs: Path) -> None:
    """The lock-step loop and a participant process refuse the same way, nothing run."""
    cfg = LoopConfig(duration_s=0.05, bus=BusConfig("socketcan", "eth0"))
    with pytest.raises(ConfigError, match="'eth0' is not a CAN device"):
        run_lockstep(cfg)
    with pytest.raises(ConfigError, match="'eth0' is not a CAN device"):
        serve_emulator(cfg, timeout_s=0.1)


def test_the_real_system() -> None:
    """Whatever this machine lacks (the kernel's SocketCAN, the device), one line with a fix;
    the virtual bus opens."""
    name = f"nocan{uuid.uuid4().hex[:6]}"
    text = refusal(BusConfig("socketcan", name))
    assert "sudo" in text
    BusConfig("virtual", None).open(fd=True).shutdown()
