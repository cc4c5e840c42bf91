"""What the subcommands share: exit codes, argument types, the bus, loop, realtime and
recording options, and the checks of outputs before anything runs."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from hil.errors import ConfigError
from hil.protocol.profiles import load_profile, shipped_profile_names

EXIT_OK = 0
EXIT_PROBLEM = 1
EXIT_USAGE = 2
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM


class UsageError(Exception):
    """A command line argparse refuses; the text is the one line printed (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a refused command line is one line on stderr (no usage block): the
    caller prints :class:`UsageError` and returns 2 instead of argparse exiting."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message} (`{self.prog} --help` lists the options)")


def _int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: a whole number >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {minimum}")
        return value

    return parse


_positive_int = _int_at_least(1)
_count = _int_at_least(0)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _add_profile_arguments(parser: argparse.ArgumentParser, *, many: bool) -> None:
    """Options shared by every subcommand that works on a bus profile."""
    names = ", ".join(shipped_profile_names())
    parser.add_argument(
        "--profile",
        metavar="NAME|PATH",
        action="append" if many else "store",
        help=f"bus profile: a shipped name ({names}) or a .toml path"
        + ("; repeatable (default: every shipped profile)" if many else ""),
    )
    parser.add_argument(
        "--rate-hz", type=_positive_float, metavar="R", help="override the control rate, Hz"
    )
    parser.add_argument(
        "--bitrate", type=_positive_float, metavar="B", help="override the nominal bit rate, bit/s"
    )
    parser.add_argument(
        "--data-bitrate",
        type=_positive_float,
        metavar="D",
        help="override the CAN FD data-phase bit rate, bit/s (FD profiles only)",
    )
    parser.add_argument("--dbc", metavar="PATH", help="DBC file (default: the shipped one)")


def _add_bus_arguments(parser: argparse.ArgumentParser, channel_help: str | None = None) -> None:
    """python-can's bus options, as python-can's own tools take them
    (:func:`hil.bus.config.add_bus_arguments`; resolved in :func:`hil.cli.program.main`)."""
    from hil.bus.config import add_bus_arguments

    add_bus_arguments(parser, channel_help=channel_help)


def _key_value(text: str) -> tuple[str, object]:
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    value: object = raw
    for conv in (int, float):
        try:
            value = conv(raw)
            break
        except ValueError:
            continue
    return key.strip(), value


def _add_loop_arguments(
    parser: argparse.ArgumentParser, *, controller: bool = True, stop: bool = True
) -> None:
    """Options of every command that closes the loop; ``controller``: the controller's
    (--controller, --set), ``stop``: --no-stop-at-end (the emulator has neither)."""
    if controller:
        parser.add_argument("--controller", default="fafs", help="controller name (default: fafs)")
        parser.add_argument(
            "--set",
            dest="controller_config",
            type=_key_value,
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="controller setting, repeatable (e.g. --set coupling=normalized --set "
            "q0_m=3.1538)",
        )
    parser.add_argument(
        "--profile",
        default=None,
        metavar="NAME|PATH",
        help="bus profile (default: fd-1M-8M, 1 kHz)",
    )
    parser.add_argument(
        "--rate-hz",
        type=_positive_float,
        metavar="R",
        help="override the profile's control rate, Hz",
    )
    parser.add_argument(
        "--duration-s", type=_positive_float, default=6.0, help="run length, s (default 6)"
    )
    parser.add_argument("--params", metavar="FILE", help="platform parameter file")
    parser.add_argument(
        "--blend-s",
        type=float,
        default=0.05,
        help="corner blend of the trajectory, s (0: exact corners; default 0.05)",
    )
    parser.add_argument(
        "--trajectory",
        metavar="CSV",
        help="workspace trajectory file (columns t,X,Y,Z,alpha,beta,gamma; default: the paper's)",
    )
    parser.add_argument("--substeps", type=int, default=2, help="plant RK4 substeps per period")
    parser.add_argument(
        "--config",
        metavar="RUN.toml",
        help="run configuration: [monitor] thresholds and reactions, [safe_stop], [faults]",
    )
    parser.add_argument(
        "--dbc", metavar="PATH", help="DBC file (default: the shipped one; must match the contract)"
    )
    if stop:
        parser.add_argument(
            "--no-stop-at-end",
            dest="stop_at_end",
            action="store_false",
            help="end the run without the safe stop (default: decelerate, quick stop, brake)",
        )
    _add_bus_arguments(parser)


ARM_HELP = "allow commanding drives on a real interface (anything but virtual and vcan)"


def _add_arm_argument(parser: argparse.ArgumentParser, help: str = ARM_HELP) -> None:
    parser.add_argument("--arm", action="store_true", help=help)


def _profile(args: argparse.Namespace) -> Any:
    """The run's bus profile (--profile, --rate-hz), validated."""
    from hil.runs.lockstep import DEFAULT_PROFILE

    profile = load_profile(args.profile or DEFAULT_PROFILE)
    return profile.replace(rate_hz=args.rate_hz) if args.rate_hz is not None else profile


def _bus_config(args: argparse.Namespace) -> Any:
    """The command's :class:`~hil.runs.lockstep.BusConfig` (resolved by
    :func:`hil.bus.config.resolve_bus_arguments`)."""
    from hil.runs.lockstep import BusConfig

    return BusConfig(args.interface, args.channel, args.bus_options)


def _check_bus(args: argparse.Namespace, *, risk: str | None = None) -> None:
    """Before anything runs or is written: the bus options against the run's profile (FD, bit
    rates), the arming check (a real bus needs --arm; a bus that does not exist is refused
    either way), then a bus other than python-can's virtual one is opened once and closed, so
    that a bus that cannot be opened is one line now (:mod:`hil.bus.opener`), not a failure
    after the outputs were created."""
    from hil.bus.arming import COMMANDS_DRIVES, check_arming
    from hil.bus.config import ResolvedBus, check_against_profile

    profile = _profile(args)
    check_against_profile(ResolvedBus(args.interface, args.channel, args.bus_options), profile)
    check_arming(args.interface, args.channel, armed=args.arm, risk=risk or COMMANDS_DRIVES)
    if args.interface != "virtual":
        _bus_config(args).open(fd=profile.fd).shutdown()


def _writable_ancestor(target: Path, option: str, text: str) -> None:
    probe = target
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{option} {text!r}: {probe} is a file, so nothing can be made under it")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {text!r}: no permission to write in {probe}")


def _check_output_dir(text: str, option: str = "--out") -> Path:
    """An output directory (created by the run if missing): refused now if it is a file, lies
    under a file, or cannot be written."""
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise ConfigError(
            f"{option} {text!r}: is a file, not a directory: name a directory (it is created "
            "if missing)"
        )
    _writable_ancestor(out, option, text)
    return out


def _check_output_file(text: str | None, option: str) -> None:
    """An output file (its directory is created if missing): refused now if it is a
    directory, lies under a file, or cannot be written."""
    if text is None:
        return
    out = Path(text)
    if out.is_dir():
        raise ConfigError(f"{option} {text!r}: is a directory: name a file")
    if out.exists() and not os.access(out, os.W_OK):
        raise ConfigError(f"{option} {text!r}: no permission to write it")
    _writable_ancestor(out.parent, option, text)


def _failed(args: argparse.Namespace, outcome: Any, written: str = "") -> int:
    """The one stderr line of a run that did not end normally; exit status 1."""
    print(f"{args.prog_name}: {outcome}{written}", file=sys.stderr)
    return EXIT_PROBLEM


def _loop_config(args: argparse.Namespace) -> object:
    from pathlib import Path

    from hil.node.trajectory import load_csv_trajectory
    from hil.runs.lockstep import DEFAULT_PROFILE, LoopConfig, load_run_config

    trajectory = (
        load_csv_trajectory(args.trajectory, blend_s=args.blend_s) if args.trajectory else None
    )
    tables = load_run_config(args.config) if args.config else {}
    return LoopConfig(
        controller=getattr(args, "controller", "fafs"),  # hil emulate has no controller
        controller_config=dict(getattr(args, "controller_config", [])),
        profile=args.profile or DEFAULT_PROFILE,
        rate_hz=args.rate_hz,
        duration_s=args.duration_s,
        params_path=args.params,
        blend_s=args.blend_s,
        substeps=args.substeps,
        bus=_bus_config(args),
        trajectory=trajectory,
        monitor=tables.get("monitor", {}),
        safe_stop=tables.get("safe_stop", {}),
        faults=tables.get("faults"),
        stop_at_end=getattr(args, "stop_at_end", True),
        dbc_path=Path(args.dbc) if args.dbc else None,
    )


def _legs(text: str) -> tuple[int, ...]:
    """'1-3', '4,5,6' or '2' -> leg numbers."""
    legs: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.partition("-")
            legs.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a leg list like 1-3 or 4,5,6") from None
    if not legs or any(not 1 <= leg <= 6 for leg in legs) or len(set(legs)) != len(legs):
        raise argparse.ArgumentTypeError(f"{text!r}: legs must be distinct numbers in 1..6")
    return tuple(sorted(legs))


def _add_process_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--timeout-s",
        type=_positive_float,
        default=10.0,
        help="stop with an error after this long without a frame (default 10)",
    )
    parser.add_argument("--stats-out", metavar="FILE", help="write the run statistics as JSON")


def _add_realtime_arguments(
    parser: argparse.ArgumentParser, *, flag_help: str, sync: bool = True
) -> None:
    """--realtime and its process levers; ``sync``: --sync, the SYNC master's source."""
    parser.add_argument("--realtime", action="store_true", help=flag_help)
    parser.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="with --realtime: SCHED_FIFO priority 1..99 (needs root or CAP_SYS_NICE)",
    )
    parser.add_argument(
        "--cpu",
        metavar="LIST",
        help="with --realtime: pin the process to these CPUs, e.g. 1 or 0-1",
    )
    if not sync:
        return
    parser.add_argument(
        "--sync",
        default="auto",
        metavar="SOURCE",
        help="with --realtime, the SYNC master: who times the SYNC, python (the loop), kernel "
        "(SocketCAN's broadcast manager) or auto (default: kernel on socketcan, else python)",
    )


def _realtime_options(args: argparse.Namespace) -> object:
    from hil.runs.realtime import RealtimeOptions, parse_cpu_list, uses_kernel_sync

    sync = getattr(args, "sync", "auto")  # hil emulate has no SYNC master
    if not args.realtime and (
        args.rt_priority is not None or args.cpu is not None or sync != "auto"
    ):
        levers = (
            "--rt-priority, --cpu and --sync"
            if hasattr(args, "sync")
            else "--rt-priority and --cpu"
        )
        raise ConfigError(f"{levers} need --realtime")
    cpus = parse_cpu_list(args.cpu) if args.cpu is not None else None
    options = RealtimeOptions(
        rt_priority=args.rt_priority,
        cpus=cpus,
        mlock=True,
        sync_source=sync,
    )
    uses_kernel_sync(options, args.interface)  # --sync kernel off SocketCAN: refused now
    return options


def _add_record_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="record every frame received and sent (raw and decoded) and the run metadata",
    )
