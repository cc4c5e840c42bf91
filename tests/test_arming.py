"""Arming interlock: only a virtual bus runs unarmed; the message names the bus and --arm. A
bus that does not exist is refused armed or not, and its message does not advise --arm."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hil.bus.arming import ARM_OPTION, LinkKind, check_arming, ip_link_kind
from hil.errors import ConfigError


def fake_link(kind: str | None) -> LinkKind:
    """A link-kind lookup that answers ``kind`` for every channel."""
    return lambda channel: kind


@pytest.fixture
def sysfs(tmp_path: Path) -> Path:
    """A sysfs tree with vcan0 (virtual), can0 (PCI controller), slcan0 (serial line, no
    parent device), eth0 (not CAN)."""
    net = tmp_path / "class" / "net"
    pci = tmp_path / "devices" / "pci0000:00" / "0000:00:1f.0"
    pci.mkdir(parents=True)
    for name, kind in (("vcan0", 280), ("can0", 280), ("slcan0", 280), ("eth0", 1)):
        (net / name).mkdir(parents=True)
        (net / name / "type").write_text(f"{kind}\n", encoding="ascii")
    os.symlink(os.path.relpath(pci, net / "can0"), net / "can0" / "device")
    return tmp_path


def refused(**kwargs: object) -> str:
    with pytest.raises(ConfigError) as info:
        check_arming(**kwargs)  # type: ignore[arg-type]
    text = str(info.value)
    assert "command real drives" in text and ARM_OPTION in text
    return text


def does_not_exist(**kwargs: object) -> str:
    """Refused as a bus that is not there: the same armed or not, and --arm not advised."""
    texts = []
    for armed in (False, True):
        with pytest.raises(ConfigError) as info:
            check_arming(**{**kwargs, "armed": armed})  # type: ignore[arg-type]
        texts.append(str(info.value))
    assert texts[0] == texts[1]
    assert ARM_OPTION not in texts[0] and "real drives" not in texts[0]
    return texts[0]


def no_kernel_problem() -> None:
    return None


def test_virtual_interface_needs_no_arming(sysfs: Path) -> None:
    check_arming("virtual", None, armed=False, sysfs_root=sysfs)
    check_arming("virtual", "any-name", armed=False, sysfs_root=sysfs)


def test_vcan_needs_no_arming(sysfs: Path) -> None:
    check_arming("socketcan", "vcan0", armed=False, sysfs_root=sysfs, link_kind=fake_link("vcan"))
    check_arming("socketcan", "vcan0", armed=False, sysfs_root=sysfs, link_kind=fake_link("vxcan"))


def test_real_can_device_is_refused_unless_armed(sysfs: Path) -> None:
    text = refused(
        interface="socketcan",
        channel="can0",
        armed=False,
        sysfs_root=sysfs,
        link_kind=fake_link(None),
    )
    assert "interface 'socketcan' channel 'can0'" in text
    assert "hardware CAN device" in text and "/class/net/can0/device -> " in text
    check_arming("socketcan", "can0", armed=True, sysfs_root=sysfs, link_kind=fake_link(None))


def test_device_without_parent_but_not_vcan_is_refused(sysfs: Path) -> None:
    # slcan: a serial-line adapter, a real bus, whose network device has no `device` link
    text = refused(
        interface="socketcan",
        channel="slcan0",
        armed=False,
        sysfs_root=sysfs,
        link_kind=fake_link("slcan"),
    )
    assert "link kind 'slcan', not vcan" in text


def test_vcan_is_refused_when_ip_cannot_confirm_it(sysfs: Path) -> None:
    text = refused(
        interface="socketcan",
        channel="vcan0",
        armed=False,
        sysfs_root=sysfs,
        link_kind=fake_link(None),
    )
    assert "could not confirm" in text


def test_a_missing_device_is_a_typo_not_a_real_bus(sysfs: Path) -> None:
    text = does_not_exist(
        interface="socketcan", channel="vcan9", sysfs_root=sysfs, kernel_problem=no_kernel_problem
    )
    assert text.startswith("bus: interface 'socketcan' channel 'vcan9': ")
    assert "there is no network device 'vcan9' on this machine" in text
    assert "sudo ip link add dev vcan9 type vcan" in text  # the fix
    assert "kernel" not in text  # this kernel has SocketCAN (the fake lookup says so)


def test_a_missing_device_on_a_kernel_without_socketcan_says_both(sysfs: Path) -> None:
    text = does_not_exist(
        interface="socketcan",
        channel="vcan0x",
        sysfs_root=sysfs,
        kernel_problem=lambda: "this kernel has no SocketCAN (errno 97)",
    )
    assert "no network device 'vcan0x'" in text and "; and this kernel has no SocketCAN" in text


def test_an_unknown_interface_name_is_a_typo_not_a_real_bus(sysfs: Path) -> None:
    text = does_not_exist(interface="socketcna", channel="vcan0", sysfs_root=sysfs)
    assert "python-can has no interface 'socketcna'" in text and "'socketcan'" in text


def test_non_can_device_and_missing_channel_are_refused(sysfs: Path) -> None:
    assert "is not a CAN device (type 1, CAN is 280)" in does_not_exist(
        interface="socketcan", channel="eth0", sysfs_root=sysfs
    )
    assert "SocketCAN needs a channel, e.g. --channel vcan0" in does_not_exist(
        interface="socketcan", channel=None, sysfs_root=sysfs
    )


@pytest.mark.parametrize(
    ("interface", "channel"),
    [("pcan", "PCAN_USBBUS1"), ("kvaser", "0"), ("ixxat", "0"), ("slcan", "/dev/ttyACM0")],
)
def test_hardware_interfaces_are_refused_unless_armed(
    sysfs: Path, interface: str, channel: str | None
) -> None:
    text = refused(interface=interface, channel=channel, armed=False, sysfs_root=sysfs)
    assert f"interface {interface!r} channel {channel!r} is a real interface" in text
    check_arming(interface, channel, armed=True, sysfs_root=sysfs)


def test_the_real_system() -> None:
    assert ip_link_kind("lo") is None  # a device without a link kind
    assert ip_link_kind("no-such-device-here") is None
    assert "no network device 'no-such-can9'" in does_not_exist(
        interface="socketcan", channel="no-such-can9"
    )
