"""Arming interlock: refuse to command a bus that may reach real drives unless armed.

A bus is *safe* (no real drive can receive a frame) when it is

* python-can's ``virtual`` interface (in-process, no hardware, no socket), or
* ``socketcan`` on a virtual CAN device: a ``vcan`` (or ``vxcan`` tunnel) network device.

Anything else -- ``socketcan`` on ``can0``, ``pcan``, ``kvaser``, ``ixxat``, ``slcan``,
``gs_usb``, ... -- is refused with :class:`~hil.errors.ConfigError` unless
the operator passed :data:`ARM_OPTION`. A bus that does not exist (an interface name python-can
does not know, a SocketCAN channel with no network device, or one that is not CAN) is refused
armed or not, with a message that says so and does not advise :data:`ARM_OPTION`.

How a SocketCAN channel is recognised as virtual (both must hold; fail closed otherwise):

1. sysfs: ``<sysfs_root>/class/net/<channel>/`` exists, its ``type`` is ``280``
   (``ARPHRD_CAN``) and it has **no** ``device`` link (a hardware CAN controller, on PCI, USB
   or SPI, has one pointing at its parent device);
2. the link kind that ``ip -d -j link show dev <channel>`` reports is ``vcan`` or ``vxcan``.
   Step 2 is needed because a serial-line adapter (``slcan``) is a real bus whose network
   device has no parent device in sysfs either. If ``ip`` cannot answer, the channel is
   refused (pass :data:`ARM_OPTION`).

:func:`check_arming` is a pure function of its arguments: the sysfs root and the link-kind
lookup are parameters, so tests run it on a fake tree.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import hil.bus.opener
from hil.bus.opener import (
    socketcan_device_problem,
    unknown_interface,
    where,
)
from hil.errors import ConfigError

ARM_OPTION = "--arm"
ARPHRD_CAN = 280
VIRTUAL_INTERFACES = frozenset({"virtual"})
VIRTUAL_LINK_KINDS = frozenset({"vcan", "vxcan"})
IP_TIMEOUT_S = 2.0

LinkKind = Callable[[str], str | None]


def ip_link_kind(channel: str) -> str | None:
    """Link kind of a network device from ``ip -d -j link show dev <channel>`` (e.g. "vcan");
    ``None`` if ``ip`` is missing, fails, or reports no kind (a plain hardware device)."""
    ip = shutil.which("ip")
    if ip is None:
        return None
    try:
        done = subprocess.run(
            [ip, "-d", "-j", "link", "show", "dev", channel],
            capture_output=True,
            text=True,
            timeout=IP_TIMEOUT_S,
            check=False,
        )
        links = json.loads(done.stdout) if done.returncode == 0 else []
    except (OSError, subprocess.TimeoutExpired, ValueError):
        return None
    for link in links if isinstance(links, list) else []:
        info = link.get("linkinfo") if isinstance(link, dict) else None
        kind = info.get("info_kind") if isinstance(info, dict) else None
        if isinstance(kind, str):
            return kind
    return None


def _hardware_verdict(channel: str, sysfs_root: str | Path) -> str | None:
    """``None`` if sysfs shows no parent device for an existing CAN device, else why not."""
    net = Path(sysfs_root) / "class" / "net" / channel
    if not net.is_dir():
        return f"there is no network device {net}"
    try:
        kind = int((net / "type").read_text(encoding="ascii").strip())
    except (OSError, ValueError):
        return f"{net / 'type'} cannot be read"
    if kind != ARPHRD_CAN:
        return f"{net} is not a CAN device (type {kind}, CAN is {ARPHRD_CAN})"
    device = net / "device"
    if os.path.lexists(device):
        target = os.readlink(device) if device.is_symlink() else str(device)
        return f"it is a hardware CAN device ({device} -> {target})"
    return None


COMMANDS_DRIVES = "frames sent on it would command real drives"
"""What an unarmed real bus risks, for the commands that send commands (demo, run, replay)."""
IMPERSONATES_DRIVES = (
    "the emulator's frames on it would pose as the drives to real devices (or command real "
    "drives through another controller)"
)
"""The same for ``hil emulate``."""


def check_arming(
    interface: str,
    channel: str | int | None,
    *,
    armed: bool,
    sysfs_root: str | Path | None = None,
    link_kind: LinkKind = ip_link_kind,
    kernel_problem: Callable[[], str | None] | None = None,
    risk: str = COMMANDS_DRIVES,
) -> None:
    """Raise :class:`ConfigError` unless the bus is virtual or ``armed`` is True.

    A bus that does not exist -- an interface name python-can does not know, a SocketCAN
    channel without a network device or one that is not CAN -- is refused armed or not, and
    the message says so without advising :data:`ARM_OPTION`: arming cannot fix a typo.
    The sources of facts about a SocketCAN channel are parameters, so that tests pass a fake
    tree and fake lookups: ``sysfs_root`` (default :data:`hil.bus.opener.SYSFS_ROOT`), ``link_kind``
    (channel -> link kind or ``None``) and ``kernel_problem`` (why the kernel has no
    SocketCAN, or ``None``; default :func:`hil.bus.opener.socketcan_kernel_problem`). ``risk``: what
    the refusal of a real bus says would happen on it.
    """
    if interface in VIRTUAL_INTERFACES:
        return
    root = Path(hil.bus.opener.SYSFS_ROOT if sysfs_root is None else sysfs_root)
    bus = where(interface, channel)
    unknown = unknown_interface(interface, channel)
    if unknown is not None:
        raise unknown
    socketcan = interface == "socketcan"
    if socketcan and not channel:
        raise ConfigError(f"{bus}: SocketCAN needs a channel, e.g. --channel vcan0")
    device = str(channel or "")  # a SocketCAN channel is given from here on (refused above)
    if socketcan:
        missing = socketcan_device_problem(device, root, kernel_problem)
        if missing is not None:
            raise ConfigError(f"{bus}: {missing}")
    if armed:
        return
    refuse = (
        f"{risk}; pass {ARM_OPTION} to run on real hardware (with the rig cleared and its "
        "emergency stop at hand)"
    )
    if not socketcan:
        raise ConfigError(
            f"{bus} is a real interface, not a virtual bus (only python-can 'virtual' and "
            f"'socketcan' on a vcan device are): {refuse}"
        )
    why = _hardware_verdict(device, root)
    if why is None:
        kind = link_kind(device)
        if kind is None:
            why = "`ip -d link show` could not confirm it is a vcan device"
        elif kind not in VIRTUAL_LINK_KINDS:
            why = f"`ip -d link show` reports link kind {kind!r}, not vcan"
    if why is not None:
        raise ConfigError(f"{bus} is not a virtual CAN device ({why}): {refuse}")
