"""Arming interlock: only a virtual bus runs unarmed; the message names the bus and --arm."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hil.arming import ARM_OPTION, LinkKind, check_arming, ip_link_kind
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


def test_missing_interface_is_refused(sysfs: Path) -> None:
    text = refused(interface="socketcan", channel="vcan9", armed=False, sysfs_root=sysfs)
    assert "interface 'socketcan' channel 'vcan9'" in text
    assert f"no network device {sysfs / 'class' / 'net' / 'vcan9'}" in text


def test_non_can_device_and_missing_channel_are_refused(sysfs: Path) -> None:
    assert "not a CAN device (type 1" in refused(
        interface="socketcan", channel="eth0", armed=False, sysfs_root=sysfs
    )
    assert "needs a channel" in refused(
        interface="socketcan", channel=None, armed=False, sysfs_root=sysfs
    )


@pytest.mark.parametrize(
    ("interface", "channel"),
    [("pcan", "PCAN_USBBUS1"), ("kvaser", "0"), ("ixxat", "0"), ("slcan", "/dev/ttyACM0")],
)
def test_hardware_interfaces_are_refused_unless_armed(
    sysfs: Path, interface: str, channel: str | None
) -> None:
    text = refused(interface=interface, channel=channel, armed=False, sysfs_root=sysfs)
    assert f"interface {interface!r} channel {channel!r} is not a virtual bus" in text
    check_arming(interface, channel, armed=True, sysfs_root=sysfs)


def test_the_real_system() -> None:
    assert ip_link_kind("lo") is None  # a device without a link kind
    assert ip_link_kind("no-such-device-here") is None
    refused(interface="socketcan", channel="no-such-can9", armed=False)
