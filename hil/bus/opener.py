"""Opening a python-can bus, and one line for every way it can fail.

:meth:`hil.runs.lockstep.BusConfig.open` opens every bus of every command (``demo``, ``run``,
``emulate``, ``compare``, ``replay --onto-bus``); for anything but the in-process buses it
calls :func:`open_python_can`. A SocketCAN channel is checked in sysfs before the socket is
opened (:func:`check_socketcan_device`), and a failure of python-can itself is translated
(:func:`open_error`). Every refusal is a :class:`~hil.errors.ConfigError` (exit status 2)
whose message names the interface and the channel, what is wrong and the fix:

============================================  ===============================================
condition                                     seen as
============================================  ===============================================
no such python-can interface (a typo)         not in ``can.interfaces.VALID_INTERFACES``
a known interface whose driver is missing     ``CanInterfaceNotImplementedError``/``ImportError``
no such network device                        no ``/sys/class/net/<channel>``, or ``ENODEV``
a network device that is not CAN              its sysfs ``type`` is not 280 (``ARPHRD_CAN``)
the device is down                            ``IFF_UP`` missing from its sysfs ``flags``
the kernel has no SocketCAN (module missing)  ``socket(AF_CAN)``: ``EAFNOSUPPORT`` (97) or
                                              ``EPROTONOSUPPORT`` (93)
an FD profile on a classical-only device      its sysfs ``mtu`` is 16, not 72
a permission problem                          ``EPERM`` / ``EACCES``
============================================  ===============================================

Where sysfs cannot be read (not Linux) the checks before opening say nothing and python-can's
own error is translated. The sysfs root is :data:`SYSFS_ROOT` (tests point it at a fake tree).
"""

from __future__ import annotations

import errno
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from hil.errors import ConfigError

SYSFS_ROOT = Path("/sys")
ARPHRD_CAN = 280
CAN_MTU = 16
CANFD_MTU = 72
IFF_UP = 0x1
_KERNEL_ERRNOS = frozenset({errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT})
_PERMISSION_ERRNOS = frozenset({errno.EPERM, errno.EACCES})


def where(interface: str, channel: str | int | None) -> str:
    """How every bus message starts: ``bus: interface 'socketcan' channel 'vcan0'``."""
    return f"bus: interface {interface!r} channel {channel!r}"


def _kernel_text(exc: OSError) -> str:
    return (
        f"this kernel has no SocketCAN (socket(AF_CAN) fails: {os.strerror(exc.errno or 0)}, "
        f"errno {exc.errno}): load it with `sudo modprobe can_raw` (and `vcan` for a virtual "
        "device); on a kernel built without CAN use tools/vcan/run-tier.sh, which boots one"
    )


def socketcan_kernel_problem() -> str | None:
    """``None`` if this kernel opens a raw CAN socket, else why not, with the fix."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "this Python has no AF_CAN: SocketCAN is Linux only"
    try:
        probe = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return _kernel_text(exc)
    probe.close()
    return None


def _net(channel: str, sysfs_root: Path | None) -> Path:
    return (SYSFS_ROOT if sysfs_root is None else Path(sysfs_root)) / "class" / "net" / channel


def _read_int(path: Path, base: int = 10) -> int | None:
    try:
        return int(path.read_text(encoding="ascii").strip(), base)
    except (OSError, ValueError):
        return None


def socketcan_device_problem(
    channel: str,
    sysfs_root: Path | None = None,
    kernel_problem: Callable[[], str | None] | None = None,
) -> str | None:
    """Why ``channel`` is no CAN network device on this machine (it does not exist, or it is
    not CAN), with the fix; ``None`` if it is one, or if sysfs cannot be read here.
    ``kernel_problem()`` (default :func:`socketcan_kernel_problem`): why the kernel has no
    SocketCAN, added to a missing device."""
    net = _net(channel, sysfs_root)
    if not net.parent.is_dir():
        return None  # no sysfs here: python-can's own error says more
    if not net.is_dir():
        text = (
            f"there is no network device {channel!r} on this machine (`ip link show` lists "
            f"them; a virtual one: sudo ip link add dev {channel} type vcan && sudo ip link "
            f"set {channel} mtu {CANFD_MTU} up)"
        )
        kernel = (kernel_problem or socketcan_kernel_problem)()
        return text if kernel is None else f"{text}; and {kernel}"
    kind = _read_int(net / "type")
    if kind is not None and kind != ARPHRD_CAN:
        return (
            f"network device {channel!r} is not a CAN device (type {kind}, CAN is "
            f"{ARPHRD_CAN}): name a CAN interface, e.g. vcan0 or can0 (`ip -br link show type "
            "can` and `... type vcan` list them)"
        )
    return None


def check_socketcan_device(channel: str, *, fd: bool, sysfs_root: Path | None = None) -> None:
    """Before a SocketCAN bus is opened: refuse a channel that is no CAN device here, is down,
    or (``fd``: the profile sends CAN FD frames) has the classical MTU."""
    head = where("socketcan", channel)
    problem = socketcan_device_problem(channel, sysfs_root)
    if problem is not None:
        raise ConfigError(f"{head}: {problem}")
    net = _net(channel, sysfs_root)
    flags = _read_int(net / "flags", 16)
    if flags is not None and not flags & IFF_UP:
        raise ConfigError(f"{head}: the device is down: sudo ip link set up {channel}")
    mtu = _read_int(net / "mtu")
    if fd and mtu is not None and mtu != CANFD_MTU:
        raise ConfigError(
            f"{head}: MTU {mtu} (classical CAN only); this profile sends CAN FD frames and needs "
            f"MTU {CANFD_MTU}: sudo ip link set {channel} mtu {CANFD_MTU} (a vcan), or "
            f"`type can ... fd on` (a CAN controller), or a classical profile (--profile "
            "classical-1M)"
        )


def _errno_of(exc: BaseException) -> int | None:
    """The errno behind a python-can or OS error (python-can keeps it as ``error_code`` or
    as the ``__cause__``)."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno is not None:
            return seen.errno
        code = getattr(seen, "error_code", None)
        if isinstance(code, int):
            return code
        seen = seen.__cause__ or seen.__context__
    return None


def unknown_interface(interface: str, channel: str | int | None) -> ConfigError | None:
    """The refusal of an interface name python-can does not know (a typo); ``None`` if known."""
    if interface in can.interfaces.VALID_INTERFACES:
        return None
    return ConfigError(
        f"{where(interface, channel)}: python-can has no interface {interface!r}: use "
        "'virtual' (in this process), 'socketcan' (vcan0, can0) or another python-can "
        "interface name"
    )


def open_error(interface: str, channel: str | int | None, exc: BaseException) -> ConfigError:
    """The one-line refusal for ``exc``, raised by python-can opening ``interface``/``channel``."""
    head = where(interface, channel)
    # python-can's CanInterfaceNotImplementedError is a NotImplementedError, and so is what
    # can.Bus(..., ignore_config=True) raises for an interface name it does not know
    if isinstance(exc, NotImplementedError | ImportError):
        unknown = unknown_interface(interface, channel)
        if unknown is not None:
            return unknown
        return ConfigError(
            f"{head}: python-can cannot load this interface ({exc}): install the driver or "
            "the Python package it needs (python-can's page of the interface names it)"
        )
    code = _errno_of(exc)
    if code in _KERNEL_ERRNOS:
        return ConfigError(f"{head}: {_kernel_text(OSError(code, os.strerror(code)))}")
    if code == errno.ENODEV:
        return ConfigError(
            f"{head}: there is no such device ({os.strerror(code)}): check the channel name "
            "(`ip link show` lists them)"
        )
    if code in _PERMISSION_ERRNOS:
        return ConfigError(
            f"{head}: permission denied ({os.strerror(code)}, errno {code}): run as a user "
            "allowed to open it (the group owning a serial adapter's /dev node, e.g. dialout, "
            "or the capability the driver needs)"
        )
    return ConfigError(
        f"{head}: cannot be opened ({type(exc).__name__}: {exc}): check the interface and the "
        "channel against python-can's page of the interface"
    )


def open_python_can(interface: str, channel: str | int, **kwargs: Any) -> can.BusABC:
    """``can.Bus(interface=..., channel=..., **kwargs)``; every failure becomes one
    :class:`ConfigError` naming the interface, the channel and the fix."""
    if interface == "socketcan":
        check_socketcan_device(str(channel), fd=bool(kwargs.get("fd")))
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except Exception as exc:  # a driver may raise anything (kvaser without canlib: NameError)
        raise open_error(interface, channel, exc) from exc
