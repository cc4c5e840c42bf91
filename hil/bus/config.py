"""A bus's configuration the python-can way: the options of python-can's own tools, resolved
as python-can resolves them.

Every subcommand that opens a bus takes python-can's bus options, added by python-can's own
:func:`can.cli.add_bus_arguments` (``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``,
``--data-bitrate``, ``--fd``, ``--timing``, ``--bus-kwargs KEY=VALUE ...``), plus
:data:`CONTEXT_OPTION` (python-can's ``config_context``: the section of the configuration file)
and :data:`PRINT_OPTION`. :func:`resolve_bus` then fills in what the command line left out with
:func:`can.util.load_config`, in python-can's order: the command line, ``can.rc``, the
``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` environment variables
(with ``_<CONTEXT>`` first), then the configuration files (``~/can.conf``, ``/etc/can.conf``,
``~/.can``, ``~/.canrc``; ``can.ini`` on Windows), section ``[<context>]`` first, then
``[default]``. That is what ``python -m can.logger`` does (``can.Bus(**options)``). One
difference: when no source names an interface, the bus is python-can's ``virtual`` on a fresh
channel (everything in this process) rather than python-can's error.

The resolved configuration is a :class:`BusOptions` beside the interface and the channel; it is
resolved once, at start, so that :data:`PRINT_OPTION` prints exactly what the command opens
(:meth:`hil.runs.lockstep.BusConfig.open` passes it to python-can with ``ignore_config``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import can.cli
import can.util

from hil.bus.opener import unknown_interface
from hil.errors import ConfigError

DEFAULT_INTERFACE = "virtual"
CONTEXT_OPTION = "--can-config-context"
PRINT_OPTION = "--print-bus-config"
OPTION_KEYS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing")
"""The keys python-can's ``create_bus_from_namespace`` takes from the command line (and
``bus_kwargs``, merged into the rest)."""
_SOURCES = (
    "the command line, python-can's CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE / CAN_CONFIG "
    "environment or its configuration file"
)


@dataclass(frozen=True)
class BusOptions:
    """What python-can is given besides the interface and the channel.

    ``fd``: ``None`` lets the profile decide (an FD profile opens the bus in CAN FD mode);
    ``True`` opens it in FD mode for a classical profile too. ``backend``: every other keyword
    argument of the backend (``--bus-kwargs``, a configuration file's other entries)."""

    bitrate: int | None = None
    data_bitrate: int | None = None
    fd: bool | None = None
    timing: can.BitTiming | can.BitTimingFd | None = None
    backend: Mapping[str, Any] = field(default_factory=dict)

    def as_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``can.Bus`` (without ``fd``, which the caller decides)."""
        kwargs = dict(self.backend)
        for key in ("bitrate", "data_bitrate", "timing"):
            value = getattr(self, key)
            if value is not None:
                kwargs[key] = value
        return kwargs


@dataclass(frozen=True)
class ResolvedBus:
    """The interface, the channel and the options a command opens, with the configuration
    context they were resolved in."""

    interface: str
    channel: str | int | None
    options: BusOptions
    context: str | None = None

    def describe(self, *, fd: bool | None = None) -> str:
        """The configuration as one JSON object (:data:`PRINT_OPTION`); ``fd``: whether the
        command opens the bus in FD mode, where known (its profile)."""
        opts = self.options
        shown = {
            "interface": self.interface,
            "channel": self.channel,
            "fd": fd if fd is not None else opts.fd,
            "bitrate": opts.bitrate,
            "data_bitrate": opts.data_bitrate,
            "timing": None if opts.timing is None else repr(opts.timing),
            "bus_kwargs": dict(opts.backend),
            "config_context": self.context,
        }
        if self.interface == DEFAULT_INTERFACE and self.channel is None:
            shown["channel"] = "(a fresh virtual channel)"
        return json.dumps(shown, indent=2, default=str)


class _QuietTiming(can.cli._BitTimingAction):
    """python-can's ``--timing`` action without its ``print`` of the timing on stdout (the
    resolved configuration is printed with :data:`PRINT_OPTION`)."""

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            super().__call__(*args, **kwargs)


def add_bus_arguments(parser: argparse.ArgumentParser, *, channel_help: str | None = None) -> None:
    """python-can's bus options (:func:`can.cli.add_bus_arguments`, group "bus arguments"),
    :data:`CONTEXT_OPTION` and :data:`PRINT_OPTION`. Changed from python-can's: the interface
    is checked when the bus is resolved, not by argparse's list of choices (a typo gets the
    one-line refusal of :mod:`hil.bus.opener`), and ``--timing`` prints nothing."""
    can.cli.add_bus_arguments(parser)
    for action in parser._actions:
        if action.dest == "interface":
            action.choices = None
            action.metavar = "INTERFACE"
            action.help = (
                "python-can interface, e.g. virtual, socketcan, pcan, kvaser, vector, gs_usb, "
                "slcan (default: python-can's configuration, else virtual)"
            )
        elif action.dest == "channel":
            action.help = channel_help or (
                "python-can channel, e.g. vcan0 or can0 (socketcan), PCAN_USBBUS1 (pcan), 0 "
                "(kvaser, vector) (default: python-can's configuration; on virtual: a fresh "
                "channel)"
            )
        elif action.dest == "timing":
            action.__class__ = _QuietTiming
    group = next(g for g in parser._action_groups if g.title == "bus arguments")
    group.description = (
        "python-can's options (as python -m can.logger): what is not given here comes from "
        "CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE, CAN_CONFIG (JSON) or a ~/.canrc / can.ini "
        "section, else python-can's virtual bus"
    )
    group.add_argument(
        CONTEXT_OPTION,
        dest="can_config_context",
        metavar="NAME",
        default=None,
        help="python-can's config context: the [NAME] section of ~/.canrc / can.ini and the "
        "CAN_*_NAME variables, before [default] and CAN_*",
    )
    group.add_argument(
        PRINT_OPTION,
        action="store_true",
        help="print the resolved bus configuration (JSON) and exit 0 without running",
    )


def given_options(args: argparse.Namespace) -> dict[str, Any]:
    """What the command line gave, as python-can's ``create_bus_from_namespace`` collects it:
    the options present (python-can's defaults are ``SUPPRESS``), ``--bus-kwargs`` merged in."""
    given: dict[str, Any] = {}
    for key in OPTION_KEYS:
        if key in args:
            given[key] = getattr(args, key)
    given.update(getattr(args, "bus_kwargs", {}))
    return given


def _configured_interface(context: str | None) -> bool:
    """Whether a python-can configuration source names an interface (load_config's sources)."""
    sources: list[Mapping[str, Any]] = [
        can.rc,
        can.util.load_environment_config(context),
        can.util.load_environment_config(),
    ]
    if context:
        sources.append(can.util.load_file_config(None, context))
    sources.append(can.util.load_file_config(None))
    return any(s.get("interface") or s.get("bustype") for s in sources)


def _whole(key: str, value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(
            f"bus: {key} {value!r} (from {_SOURCES}) is not a whole number of bit/s > 0: "
            f"e.g. {key}=1000000"
        )
    return value


def resolve_bus(given: Mapping[str, Any], context: str | None = None) -> ResolvedBus:
    """The bus configuration from ``given`` (:func:`given_options`) and python-can's sources
    (:func:`can.util.load_config`, with ``context``); python-can's ``virtual`` interface when
    none names one. A value python-can or the checks refuse is one :class:`ConfigError`."""
    config = dict(given)
    named = config.get("interface")
    if named and (unknown := unknown_interface(str(named), config.get("channel"))) is not None:
        raise unknown  # a typo on the command line: the line of hil.bus.opener
    try:
        if not named and not _configured_interface(context):
            config["interface"] = DEFAULT_INTERFACE
        resolved: dict[str, Any] = dict(can.util.load_config(config=config, context=context))
    except can.CanInterfaceNotImplementedError as exc:
        raise ConfigError(
            f"bus: {exc} (from {_SOURCES}): use 'virtual' (in this process), 'socketcan' "
            "(vcan0, can0) or another python-can interface name"
        ) from exc
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f'bus: CAN_CONFIG is not a JSON object ({exc}): e.g. CAN_CONFIG=\'{{"bitrate": '
            "500000}'"
        ) from exc
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"bus: python-can refuses the configuration: {exc}") from exc
    interface = resolved.pop("interface")
    if not isinstance(interface, str):
        raise ConfigError(f"bus: interface {interface!r} is not a python-can interface name")
    channel = resolved.pop("channel", None)
    if channel is not None and not isinstance(channel, str | int):
        channel = str(channel)  # a float from a configuration file, say
    fd = resolved.pop("fd", None)
    timing = resolved.pop("timing", None)
    if timing is not None and not isinstance(timing, can.BitTiming | can.BitTimingFd):
        raise ConfigError(f"bus: timing {timing!r} is not a python-can bit timing")
    options = BusOptions(
        bitrate=_whole("bitrate", resolved.pop("bitrate", None)),
        data_bitrate=_whole("data_bitrate", resolved.pop("data_bitrate", None)),
        fd=None if fd is None else bool(fd),
        timing=timing,
        backend=resolved,
    )
    return ResolvedBus(interface, channel, options, context)


def resolve_bus_arguments(args: argparse.Namespace) -> ResolvedBus:
    """:func:`resolve_bus` of a parsed command line (:func:`add_bus_arguments`); the result is
    also set on ``args``: ``interface``, ``channel`` and ``bus_options``."""
    bus = resolve_bus(given_options(args), args.can_config_context)
    args.interface, args.channel, args.bus_options = bus.interface, bus.channel, bus.options
    return bus


def _bitrates(options: BusOptions) -> tuple[float | None, float | None]:
    """The nominal and data bit rates the options set (the timing's where it has them)."""
    nominal: float | None = options.bitrate
    data: float | None = options.data_bitrate
    timing = options.timing
    if isinstance(timing, can.BitTimingFd):
        nominal, data = timing.nom_bitrate, timing.data_bitrate
    elif isinstance(timing, can.BitTiming):
        nominal = timing.bitrate
    return nominal, data


def check_against_profile(bus: ResolvedBus, profile: Any) -> None:
    """Refuse bus options that contradict the profile the command runs: ``fd`` false for an
    FD profile, a bit rate other than the profile's (the schedule and the bus-load budget,
    ``hil busload``, assume the profile's)."""
    opts = bus.options
    name = getattr(profile, "name", "?")
    if opts.fd is False and profile.fd:
        raise ConfigError(
            f"bus: fd False (from {_SOURCES}), but the profile {name} sends CAN FD frames: "
            "drop fd=False, or run a classical profile (--profile classical-1M)"
        )
    nominal, data = _bitrates(opts)
    checks: Sequence[tuple[str, float | None, float | None]] = (
        ("bitrate", nominal, profile.bitrate_bit_s),
        ("data_bitrate", data, profile.data_bitrate_bit_s if profile.fd else None),
    )
    for key, value, expected in checks:
        if value is not None and expected is not None and float(value) != float(expected):
            raise ConfigError(
                f"bus: {key} {value:g} bit/s, but the profile {name} runs the bus at "
                f"{expected:g} bit/s (its schedule and bus load assume it): give {key} "
                f"{expected:g}, or a profile file with {value:g} (--profile FILE.toml)"
            )
