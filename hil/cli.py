"""The ``hil`` command line (also ``python -m hil``; ``plant-emulator`` is ``hil emulate``).

Subcommands register themselves in :data:`_COMMANDS` (name -> (adder, runner)); a new one needs
an ``_add_<name>(subparsers)`` that declares its options and a ``_run_<name>(args) -> int``.

Exit status, the same for every subcommand (README "Exit status"):

* 0 -- the command did what was asked and the run ended normally;
* 1 -- it ran but failed: a safety stop (a monitor trip), a run that never became active, a
  drive that faulted (``emulate``), differences found (``replay``), a damaged log, a profile
  over the bus budget (``busload``), a run that failed on the way (:class:`~hil.errors.RunError`:
  a timeout, a frame the bus refused);
* 2 -- a usage or configuration error (a bad option or file, a bus that cannot be opened, a real
  bus without ``--arm``), found before anything runs;
* 130 / 143 -- SIGINT / SIGTERM (128 + the signal number), after the run's recording was
  closed cleanly (summary and index written).

Every failure is one line on stderr, ``hil <command>: ...``, naming what was wrong and the
fix; no traceback reaches the user (an unexpected exception is one line too, exit 1:
``HIL_TRACEBACK=1`` shows where it came from). Log records of the libraries (the controller's
lifecycle transitions, python-can) go to stdout with the run's report.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import can

from hil.errors import ConfigError, HilError, LogDamagedError, RunError
from hil.platform.errors import PlantError
from hil.protocol.busload import bus_load, format_report
from hil.protocol.codec import Protocol
from hil.protocol.profiles import load_profile, shipped_profile_names

EXIT_OK = 0
EXIT_PROBLEM = 1
EXIT_USAGE = 2
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM
EXPORT_SUFFIXES = (".log", ".asc", ".blf", ".csv")
"""The python-can formats ``replay --export`` writes (can.Logger picks the writer by suffix)."""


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


def _add_busload(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "busload",
        help="worst-case bus load of a profile",
        description=(
            "Print per-frame worst-case bits, the bus time per control cycle, the load and the "
            "highest control rate within the 70 % limit. Exit status 1 if a profile is over it."
        ),
    )
    _add_profile_arguments(parser, many=True)


def _run_busload(args: argparse.Namespace) -> int:
    protocol = Protocol.load(args.dbc)
    names = args.profile or list(shipped_profile_names())
    # --data-bitrate applies to the FD profiles of the default set, to any profile named.
    status = EXIT_OK
    reports = []
    for name in names:
        profile = load_profile(name)
        profile = profile.replace(
            rate_hz=args.rate_hz,
            bitrate_bit_s=args.bitrate,
            data_bitrate_bit_s=args.data_bitrate if profile.fd or args.profile else None,
        )
        load = bus_load(profile, protocol=protocol)
        reports.append(format_report(load))
        if not load.ok:
            status = EXIT_PROBLEM
    print("\n\n".join(reports))
    return status


def _add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's own conventions: an interface name and a channel."""
    parser.add_argument(
        "--interface", default="virtual", help="python-can interface (default: virtual)"
    )
    parser.add_argument(
        "--channel",
        default=None,
        help="python-can channel, e.g. vcan0 or can0 (default: a fresh virtual channel)",
    )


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


def _check_bus(args: argparse.Namespace, *, fd: bool, risk: str | None = None) -> None:
    """Before anything runs or is written: the arming check (a real bus needs --arm; a bus
    that does not exist is refused either way), then a bus other than python-can's virtual
    one is opened once and closed, so that a bus that cannot be opened is one line now
    (:mod:`hil.bus.opener`), not a failure after the outputs were created."""
    from hil.bus.arming import COMMANDS_DRIVES, check_arming
    from hil.runs.lockstep import BusConfig

    check_arming(args.interface, args.channel, armed=args.arm, risk=risk or COMMANDS_DRIVES)
    if args.interface != "virtual":
        BusConfig(args.interface, args.channel).open(fd=fd).shutdown()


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
    from hil.runs.lockstep import DEFAULT_PROFILE, BusConfig, LoopConfig, load_run_config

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
        bus=BusConfig(interface=args.interface, channel=args.channel),
        trajectory=trajectory,
        monitor=tables.get("monitor", {}),
        safe_stop=tables.get("safe_stop", {}),
        faults=tables.get("faults"),
        stop_at_end=getattr(args, "stop_at_end", True),
        dbc_path=Path(args.dbc) if args.dbc else None,
    )


def _add_demo(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the paper's trajectory over CAN in lock-step, against Table 2",
        description=(
            "Run the paper's trajectory with a controller in lock-step over the bus and write "
            "results.json, table2.md, stats.json, run.mcap and the figures to --out."
        ),
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    _add_realtime_arguments(
        parser,
        flag_help="wall-clock time at the profile's rate (emulator in a thread of this "
        "process); adds the realtime statistics and latency.png",
    )
    parser.add_argument(
        "--emulator",
        choices=("thread", "process"),
        default="thread",
        help="with --realtime: the emulator in a thread of this process (default) or in a "
        "child process (its own interpreter, on a socket pair)",
    )
    _add_loop_arguments(parser)
    _add_arm_argument(parser)


def _run_demo(args: argparse.Namespace) -> int:
    from hil.runs.demo import run_demo

    out_dir = _check_output_dir(args.out)
    options = _realtime_options(args)
    cfg = _loop_config(args)
    _check_bus(args, fd=_profile(args).fd)
    out = run_demo(
        cfg,  # type: ignore[arg-type]
        out_dir,
        plots=not args.no_plots,
        realtime=options if args.realtime else None,  # type: ignore[arg-type]
        emulator=args.emulator,
    )
    if not out["outcome"].ok:
        written = f" (written: results.json with the trip, the log, {len(out['figures'])} figures)"
        return _failed(args, out["outcome"], written)
    return EXIT_OK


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


def _add_run(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "run",
        help="the controller as its own process (some or all leg units, SYNC master)",
        description=(
            "Run leg units on the configured bus. The SYNC master (default) starts the nodes "
            "(NMT start, waits for every heartbeat) and then drives the cycles: in lock-step it "
            "sends SYNC k+1 once every leg's command of cycle k is on the bus; with --realtime "
            "it sends SYNC on a fixed-rate monotonic clock and prints the cycle statistics."
        ),
    )
    _add_loop_arguments(parser)
    parser.add_argument("--legs", type=_legs, default=(1, 2, 3, 4, 5, 6), help="e.g. 1-3")
    parser.add_argument(
        "--no-sync-master",
        dest="sync_master",
        action="store_false",
        help="another controller process sends the SYNC (split controller)",
    )
    _add_realtime_arguments(parser, flag_help="fixed-rate wall-clock loop")
    _add_process_arguments(parser)
    _add_record_argument(parser)
    _add_arm_argument(parser)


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


def _print_stats(stats: object, path: str | None) -> None:
    import json

    from hil.runs.processes import write_stats

    print(json.dumps(vars(stats), indent=2, default=str))
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_stats(path, [stats])  # type: ignore[list-item]


def _check_process_outputs(args: argparse.Namespace) -> None:
    _check_output_file(args.record, "--record")
    _check_output_file(args.stats_out, "--stats-out")


VIRTUAL_ALONE = (
    "python-can's 'virtual' bus does not cross processes: give the participants a shared bus, "
    "e.g. --interface socketcan --channel vcan0"
)


def _alone_on_virtual(args: argparse.Namespace, exc: RunError) -> RunError:
    """A participant process that waited in vain on python-can's virtual bus: say why."""
    if args.interface == "virtual":
        return RunError(f"{exc} ({VIRTUAL_ALONE})")
    return exc


def _recording_config(args: argparse.Namespace) -> object:
    cfg = _loop_config(args)
    if args.record:
        cfg.record_path = Path(args.record)  # type: ignore[attr-defined]
    return cfg


def _run_run(args: argparse.Namespace) -> int:
    from hil.runs.lockstep import build_trajectory
    from hil.runs.outcome import run_outcome
    from hil.runs.processes import LockstepTimeoutError, run_controller

    _check_process_outputs(args)
    options = _realtime_options(args)
    cfg = _recording_config(args)
    profile = _profile(args)
    _check_bus(args, fd=profile.fd)
    try:
        stats = run_controller(
            cfg,  # type: ignore[arg-type]
            legs=args.legs,
            sync_master=args.sync_master,
            timeout_s=args.timeout_s,
            realtime=args.realtime,
            options=options,  # type: ignore[arg-type]
        )
    except LockstepTimeoutError as exc:
        raise _alone_on_virtual(args, exc) from exc
    outcome = run_outcome(
        stats.extra,
        period_s=profile.period_s,
        start_s=build_trajectory(cfg).start_s,  # type: ignore[arg-type]
    )
    stats.extra["outcome"] = "normal end" if outcome.ok else outcome.as_dict()
    _print_stats(stats, args.stats_out)
    return EXIT_OK if outcome.ok else _failed(args, outcome)


EMULATE_DESCRIPTION = (
    "Emulate the six drives on the configured bus: answer the NMT start, then every SYNC with "
    "feedback, advancing the plant one control period per SYNC, until the master's NMT stop. "
    "Exit status 1 when a drive faulted or the drives were never all enabled. The same as "
    "`hil emulate` / `plant-emulator`."
)


def _add_emulate(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "emulate",
        help="the plant emulator (six drives) as its own process",
        description=EMULATE_DESCRIPTION,
    )
    _add_emulate_arguments(parser)


def _add_emulate_arguments(parser: argparse.ArgumentParser) -> None:
    """The emulator's options (``hil emulate`` and ``plant-emulator``): the plant, the run's
    timing and trajectory (its start pose), the fault plan, the bus; no controller options."""
    _add_loop_arguments(parser, controller=False, stop=False)
    _add_process_arguments(parser)
    _add_record_argument(parser)
    _add_realtime_arguments(
        parser,
        flag_help="the drives keep their own clock: a missing SYNC trips their watchdog",
        sync=False,
    )
    _add_arm_argument(
        parser, help="allow the emulated drives on a real interface (anything but virtual and vcan)"
    )


def _run_emulate(args: argparse.Namespace) -> int:
    from hil.bus.arming import IMPERSONATES_DRIVES
    from hil.runs.outcome import emulator_outcome
    from hil.runs.processes import LockstepTimeoutError, serve_emulator

    _check_process_outputs(args)
    options = _realtime_options(args)
    cfg = _recording_config(args)
    _check_bus(args, fd=_profile(args).fd, risk=IMPERSONATES_DRIVES)
    try:
        stats = serve_emulator(
            cfg,  # type: ignore[arg-type]
            timeout_s=args.timeout_s,
            realtime=args.realtime,
            options=options,  # type: ignore[arg-type]
        )
    except LockstepTimeoutError as exc:
        raise _alone_on_virtual(args, exc) from exc
    outcome = emulator_outcome(stats.extra)
    stats.extra["outcome"] = "normal end" if outcome.ok else outcome.as_dict()
    _print_stats(stats, args.stats_out)
    return EXIT_OK if outcome.ok else _failed(args, outcome)


def _controller_key_value(text: str) -> tuple[str, str, object]:
    """'pid.Kd=4500' -> ('pid', 'Kd', 4500.0)."""
    name, dot, rest = text.partition(".")
    if not dot or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not CONTROLLER.KEY=VALUE")
    key, value = _key_value(rest)
    return name.strip(), key, value


def _add_compare(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from hil.runs.compare import CONTROLLERS

    parser = subparsers.add_parser(
        "compare",
        help="every controller over the same loop in lock-step, against Table 2 (and beyond)",
        description=(
            "Run fafs, as, ccc and pid on the paper's trajectory in lock-step over the bus and "
            "write results.json, table2.md, report.md, stats.json and Figs. 2-9 to --out; "
            "with --beyond also DIR/beyond/ (payload, noise, frame loss, control rate). A run "
            "that stops on a trip is reported with its reason and time and the rest completes; "
            "exit status 1 if a run of the nominal comparison did not end normally."
        ),
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument(
        "--beyond", action="store_true", help="also the beyond-paper scenarios (DIR/beyond)"
    )
    parser.add_argument(
        "--record", action="store_true", help="write each run's MCAP log to DIR/logs/<run>.mcap"
    )
    parser.add_argument(
        "--jobs",
        type=_positive_int,
        default=None,
        metavar="N",
        help="worker processes, >= 1 (default: CPUs)",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    _add_loop_arguments(parser, controller=False)
    _add_arm_argument(parser)
    parser.add_argument(
        "--controller",
        dest="compare_controllers",
        default=",".join(CONTROLLERS),
        metavar="LIST",
        help=f"comma-separated controllers (default: {','.join(CONTROLLERS)})",
    )
    parser.add_argument(
        "--set",
        dest="compare_config",
        type=_controller_key_value,
        action="append",
        default=[],
        metavar="CONTROLLER.KEY=VALUE",
        help="a controller's setting, repeatable (e.g. --set pid.Kd=4500)",
    )


def _run_compare(args: argparse.Namespace) -> int:
    from hil.runs.compare import default_jobs, run_compare

    out_dir = _check_output_dir(args.out)
    controllers = [n.strip() for n in args.compare_controllers.split(",") if n.strip()]
    if not controllers:
        raise ConfigError(f"--controller {args.compare_controllers!r}: names no controller")
    configs: dict[str, dict[str, object]] = {}
    for name, key, value in args.compare_config:
        configs.setdefault(name, {})[key] = value
    cfg = _loop_config(args)  # the controller and its settings: per run
    _check_bus(args, fd=_profile(args).fd)
    result = run_compare(
        cfg,  # type: ignore[arg-type]
        out_dir,
        controllers=controllers,
        configs=configs,
        beyond=args.beyond,
        plots=not args.no_plots,
        jobs=args.jobs if args.jobs is not None else default_jobs(),
        progress=lambda line: print(f"  ran {line}", flush=True),
        record=args.record,
    )
    print((out_dir / "report.md").read_text(encoding="utf-8"))
    for key, outcome in result.beyond_failed.items():  # results of their condition
        print(f"beyond: {key}: {outcome}")
    print(f"wrote {len(result.files)} files to {args.out}; wall time {result.wall_s:.1f} s")
    failed = result.failed
    if failed:
        name, outcome = next(iter(failed.items()))
        more = f" (and {len(failed) - 1} more runs)" if len(failed) > 1 else ""
        return _failed(args, f"run {name}: {outcome}{more}; the rest of the comparison is written")
    return EXIT_OK


def _add_replay(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="read a recorded run: against the controller, onto a bus, export, import",
        description=(
            "Read an MCAP log of a run (hil demo's run.mcap). --against-controller: feed the "
            "logged drive frames to a fresh controller in lock-step and report every command "
            "frame that differs from the logged one (exit status 1 on any difference). "
            "--export OUT.{log,asc,blf,csv}: write the raw frames with python-can. "
            "--import OUT.mcap: read LOG in any python-can format into an MCAP log. "
            "--onto-bus: send the logged frames on a bus with their logged timing, scaled by "
            "--speed or as fast as possible, optionally only some senders or messages. "
            "A damaged log is processed as far as readable, then exit status 1."
        ),
    )
    parser.add_argument("log", metavar="LOG", help="MCAP log (with --import: a python-can log)")
    parser.add_argument(
        "--against-controller",
        action="store_true",
        help="replay the drives' frames against the controller, compare its commands",
    )
    parser.add_argument(
        "--set",
        dest="controller_config",
        type=_key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a setting of the logged controller configuration, repeatable",
    )
    parser.add_argument(
        "--accept-dbc-mismatch",
        action="store_true",
        help="go on with a log recorded with another DBC version",
    )
    parser.add_argument(
        "--max-differences",
        type=_count,
        default=50,
        metavar="N",
        help="print at most N >= 0 differences (all are counted; default 50, 0: all)",
    )
    parser.add_argument(
        "--export", metavar="OUT", help="write the raw frames (.log .asc .blf .csv)"
    )
    parser.add_argument(
        "--import", dest="import_to", metavar="OUT.mcap", help="convert a python-can log to MCAP"
    )
    onto = parser.add_argument_group("onto a bus")
    onto.add_argument(
        "--onto-bus",
        action="store_true",
        help="send the logged frames on --interface/--channel with their logged timing",
    )
    onto.add_argument("--interface", default="virtual", help="python-can interface")
    onto.add_argument("--channel", default=None, help="python-can channel (needed: e.g. vcan0)")
    timing = onto.add_mutually_exclusive_group()
    timing.add_argument(
        "--speed",
        type=_positive_float,
        default=1.0,
        metavar="X",
        help="time scale: 2 replays twice as fast (default 1: the original timing)",
    )
    timing.add_argument(
        "--as-fast-as-possible", action="store_true", help="no waiting between frames"
    )
    onto.add_argument(
        "--only-senders",
        metavar="NODE,...",
        help="only the messages of these DBC senders (e.g. DRIVE_1,DRIVE_2)",
    )
    onto.add_argument(
        "--only-messages", metavar="NAME,...", help="only these DBC messages (e.g. SYNC_FD)"
    )
    onto.add_argument(
        "--arm",
        action="store_true",
        help=(
            "allow sending onto a real interface (anything but virtual and vcan): the logged "
            "command frames would command the drives on it"
        ),
    )


def _names(text: str | None) -> list[str] | None:
    return None if text is None else [n.strip() for n in text.split(",") if n.strip()]


def _replay_onto_bus(args: argparse.Namespace, frames: list[Any]) -> None:
    from hil.logs.replay import replay_onto_bus, select_frames
    from hil.runs.lockstep import BusConfig

    chosen = select_frames(
        frames,
        Protocol.load(),
        senders=_names(args.only_senders),
        messages=_names(args.only_messages),
    )
    fd = any(msg.is_fd for _, msg in chosen)
    speed = None if args.as_fast_as_possible else args.speed
    with BusConfig(args.interface, args.channel).open(fd=fd) as bus:
        sent = replay_onto_bus(chosen, bus, speed=speed)
    timing = "as fast as possible" if speed is None else f"at speed {speed:g}"
    print(f"sent {sent} of {len(frames)} frames onto {args.interface} {args.channel} {timing}")


def _run_replay(args: argparse.Namespace) -> int:
    from hil.logs.replay import import_log, read_log

    if args.export and Path(args.export).suffix.lower() not in EXPORT_SUFFIXES:
        raise ConfigError(
            f"--export {args.export!r}: unknown format {Path(args.export).suffix or '(none)'!r}: "
            f"name a file ending in {', '.join(EXPORT_SUFFIXES)}"
        )
    _check_output_file(args.export, "--export")
    _check_output_file(args.import_to, "--import")
    if args.onto_bus:
        from hil.bus.arming import check_arming

        # the log holds command frames (controlwords, forces): onto a real rig they move drives
        check_arming(args.interface, args.channel, armed=args.arm)
        if args.channel is None:
            raise HilError("replay --onto-bus: give the bus with --channel (e.g. vcan0)")
    if args.import_to:
        if args.against_controller or args.export:
            raise HilError("replay: --import works alone (replay or export the MCAP it writes)")
        try:
            count = import_log(args.log, args.import_to)
        except (OSError, ValueError) as exc:
            raise HilError(f"replay: cannot import '{args.log}': {exc}") from exc
        print(f"imported {count} frames from {args.log} into {args.import_to}")
        return EXIT_OK
    contents = read_log(args.log)
    damage = contents.error
    if damage is not None and not contents.frames:
        raise LogDamagedError(str(damage))  # nothing to replay or export: no output file
    for warning in contents.warnings:
        print(warning, file=sys.stderr)
    try:
        status = _replay_actions(args, contents)
    except HilError as exc:
        if damage is None:
            raise
        # what the damaged log lacks (its metadata, ...) stopped the action: one line for both
        raise LogDamagedError(f"{damage}; the replay stopped on it: {exc}") from exc
    if damage is not None:
        raise LogDamagedError(str(damage))
    return status


def _replay_actions(args: argparse.Namespace, contents: Any) -> int:
    """--export, --onto-bus and --against-controller on the frames read; the exit status."""
    from hil.logs.replay import check_dbc, export_log, replay_against_controller

    status = EXIT_OK
    buses = sorted({bus for bus, _ in contents.frames})
    print(f"{args.log}: {len(contents.frames)} frames read (buses: {', '.join(buses) or '-'})")
    if args.export:
        count = export_log(contents.frames, args.export)
        print(f"exported {count} frames to {args.export}")
    if args.onto_bus:
        _replay_onto_bus(args, contents.frames)
    if args.against_controller:
        protocol = Protocol.load()
        warning = check_dbc(contents, protocol, accept_mismatch=args.accept_dbc_mismatch)
        if warning:
            print(warning, file=sys.stderr)
        report = replay_against_controller(contents, dict(args.controller_config))
        shown = report.differences
        if args.max_differences > 0:
            shown = shown[: args.max_differences]
        for diff in shown:
            print(f"  {diff}")
        if len(shown) < len(report.differences):
            print(f"  ... and {len(report.differences) - len(shown)} more")
        for problem in report.problems:
            print(f"  run: {problem}")
        if not report.network_ready:
            print("warning: the controller saw no complete start-up handshake in the log")
        print(report.lifecycle_text())
        print(report.summary())
        if report.differences or report.problems:
            status = EXIT_PROBLEM
    return status


_Adder = Callable[["argparse._SubParsersAction[Any]"], None]  # subcommand parsers: _Parser
_COMMANDS: dict[str, tuple[_Adder, Callable[[argparse.Namespace], int]]] = {
    "busload": (_add_busload, _run_busload),
    "demo": (_add_demo, _run_demo),
    "run": (_add_run, _run_run),
    "emulate": (_add_emulate, _run_emulate),
    "compare": (_add_compare, _run_compare),
    "replay": (_add_replay, _run_replay),
}


PROGRAMS = {"emulate": "plant-emulator"}
"""Subcommands that are also a program of their own (``[project.scripts]``)."""


def _parser(program: str | None = None) -> argparse.ArgumentParser:
    """``hil`` with its subcommands, or (``program``, a key of :data:`PROGRAMS`) that one
    subcommand as its own program: its name, only its options."""
    if program is not None:
        parser = _Parser(prog=PROGRAMS[program], description=EMULATE_DESCRIPTION)
        _add_emulate_arguments(parser)
        parser.set_defaults(command=program)
        return parser
    parser = _Parser(
        prog="hil", description="Stewart platform hardware-in-the-loop bridge over CAN."
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for adder, _ in _COMMANDS.values():
        adder(subparsers)
    return parser


def _parse_args(argv: Sequence[str] | None, program: str | None = None) -> argparse.Namespace:
    """The parsed command line (a refused one raises :class:`UsageError`, --help exits 0)."""
    args, extra = _parser(program).parse_known_args(argv)
    args.prog_name = PROGRAMS[program] if program is not None else f"hil {args.command}"
    if extra:  # named by the subcommand, not by `hil`
        raise UsageError(
            f"{args.prog_name}: error: unrecognized arguments: {' '.join(extra)} "
            f"(`{args.prog_name} --help` lists the options)"
        )
    return args


class Terminated(SystemExit):
    """SIGTERM, raised in the main thread so that ``finally:`` blocks (the recorder) run."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated(EXIT_SIGTERM)


def _on_sigint(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


class _StdoutHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Log records, message only, on whatever ``sys.stdout`` is when they are emitted."""

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(logging.Formatter("%(message)s"))

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stdout

    @stream.setter
    def stream(self, value: Any) -> None:
        pass  # always the current sys.stdout


def _route_logging() -> logging.Handler:
    """Library log records (the lifecycle's transitions at WARNING, python-can's messages)
    to stdout with the run's report, so that stderr holds only the line that says why a
    command failed. Returns the handler, removed again by :func:`main`."""
    handler = _StdoutHandler()
    logging.getLogger().addHandler(handler)
    return handler


def _install_signal_handlers() -> dict[int, object]:
    """SIGINT -> KeyboardInterrupt, SIGTERM -> :class:`Terminated`; returns the old handlers
    (installed only from the main thread, where Python delivers signals)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    old: dict[int, object] = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, _on_sigint)
    signal.signal(signal.SIGTERM, _on_sigterm)
    return old


def _os_error_text(exc: OSError) -> str:
    where = f" '{exc.filename}'" if exc.filename is not None else ""
    return f"{exc.strerror or exc}{where}"


def main(argv: Sequence[str] | None = None, *, program: str | None = None) -> int:
    """Entry point of ``hil`` (``program="emulate"``: ``plant-emulator``); returns the exit
    status (module doc). Every failure is one line on stderr."""
    try:
        args = _parse_args(argv, program)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_USAGE
    name = args.prog_name
    _, run = _COMMANDS[args.command]
    old = _install_signal_handlers()
    log_handler = _route_logging()
    try:
        return run(args)
    except LogDamagedError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_PROBLEM
    except RunError as exc:  # it ran and failed on the way (a timeout, a refused frame)
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_PROBLEM
    except (HilError, PlantError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{name}: interrupted (SIGINT)", file=sys.stderr)
        return EXIT_SIGINT
    except Terminated:
        print(f"{name}: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_SIGTERM
    except can.CanError as exc:  # the bus failed during the run (opening it is checked first)
        print(f"{name}: error: bus: {exc}", file=sys.stderr)
        return EXIT_PROBLEM
    except OSError as exc:  # a file or device failed during the run (inputs are checked first)
        print(f"{name}: error: {_os_error_text(exc)}", file=sys.stderr)
        return EXIT_PROBLEM
    except Exception as exc:  # a bug: one line all the same; HIL_TRACEBACK=1 shows where
        if os.environ.get("HIL_TRACEBACK"):
            raise
        print(
            f"{name}: internal error: {type(exc).__name__}: {exc} (a bug: please report it with "
            "the command line; HIL_TRACEBACK=1 prints the traceback)",
            file=sys.stderr,
        )
        return EXIT_PROBLEM
    finally:
        logging.getLogger().removeHandler(log_handler)
        for sig, handler in old.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]


if __name__ == "__main__":
    sys.exit(main())
