"""The ``hil`` command line (also ``python -m hil``).

Subcommands register themselves in :data:`_COMMANDS` (name -> (adder, runner)); a new one needs
an ``_add_<name>(subparsers)`` that declares its options and a ``_run_<name>(args) -> int``.
Exit status: 0 success, 1 the command ran and found a problem (e.g. a profile over the bus
budget), 2 a usage or configuration error; ``demo``, ``run`` and ``emulate`` stopped by SIGINT
exit with 130 and by SIGTERM with 143 (128 + the signal number), after closing their MCAP
recording cleanly (summary and index written).
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

from hil.errors import ConfigError, HilError, LogDamagedError
from hil.protocol.busload import bus_load, format_report
from hil.protocol.codec import Protocol
from hil.protocol.profiles import load_profile, shipped_profile_names
from plant_emulator.errors import PlantError

EXIT_OK = 0
EXIT_PROBLEM = 1
EXIT_USAGE = 2
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM
SIGNAL_HANDLED = ("demo", "run", "emulate")
"""Commands that run a loop: SIGINT/SIGTERM unwind them, so their recorder closes the file."""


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


def _add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of every command that closes the loop."""
    parser.add_argument("--controller", default="fafs", help="controller name (default: fafs)")
    parser.add_argument(
        "--set",
        dest="controller_config",
        type=_key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="controller setting, repeatable (e.g. --set coupling=normalized --set q0_m=3.1538)",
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
    parser.add_argument(
        "--no-stop-at-end",
        dest="stop_at_end",
        action="store_false",
        help="end the run without the safe stop (default: decelerate, quick stop, brake)",
    )
    _add_bus_arguments(parser)


def _add_arm_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--arm",
        action="store_true",
        help="allow commanding drives on a real interface (anything but virtual and vcan)",
    )


def _check_armed(args: argparse.Namespace) -> None:
    from hil.arming import check_arming

    check_arming(args.interface, args.channel, armed=args.arm)


def _loop_config(args: argparse.Namespace) -> object:
    from pathlib import Path

    from hil.lockstep import DEFAULT_PROFILE, BusConfig, LoopConfig, load_run_config
    from hil.trajectory import load_csv_trajectory

    trajectory = (
        load_csv_trajectory(args.trajectory, blend_s=args.blend_s) if args.trajectory else None
    )
    tables = load_run_config(args.config) if args.config else {}
    return LoopConfig(
        controller=args.controller,
        controller_config=dict(args.controller_config),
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
        stop_at_end=args.stop_at_end,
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
    from pathlib import Path

    from hil.demo import run_demo

    _check_armed(args)
    options = _realtime_options(args)
    out = run_demo(
        _loop_config(args),  # type: ignore[arg-type]
        Path(args.out),
        plots=not args.no_plots,
        realtime=options if args.realtime else None,  # type: ignore[arg-type]
        emulator=args.emulator,
    )
    if args.realtime and out["stats"].get("phase") != "inactive":
        trips = out["stats"].get("monitor_trips") or ["never became active"]
        print(f"hil demo: the realtime run stopped on a trip: {trips[0]}", file=sys.stderr)
        return EXIT_PROBLEM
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


def _add_realtime_arguments(parser: argparse.ArgumentParser, *, flag_help: str) -> None:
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
    parser.add_argument(
        "--sync",
        default="auto",
        metavar="SOURCE",
        help="with --realtime, the SYNC master: who times the SYNC, python (the loop), kernel "
        "(SocketCAN's broadcast manager) or auto (default: kernel on socketcan, else python)",
    )


def _realtime_options(args: argparse.Namespace) -> object:
    from hil.realtime import RealtimeOptions, parse_cpu_list, uses_kernel_sync

    if not args.realtime and (
        args.rt_priority is not None or args.cpu is not None or args.sync != "auto"
    ):
        raise ConfigError("--rt-priority, --cpu and --sync need --realtime")
    cpus = parse_cpu_list(args.cpu) if args.cpu is not None else None
    options = RealtimeOptions(
        rt_priority=args.rt_priority,
        cpus=cpus,
        mlock=True,
        cpu_latency=True,
        sync_source=args.sync,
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

    from hil.processes import write_stats

    print(json.dumps(vars(stats), indent=2, default=str))
    if path:
        write_stats(path, [stats])  # type: ignore[list-item]


def _recording_config(args: argparse.Namespace) -> object:
    from pathlib import Path

    cfg = _loop_config(args)
    if args.record:
        cfg.record_path = Path(args.record)  # type: ignore[attr-defined]
    return cfg


def _run_run(args: argparse.Namespace) -> int:
    from hil.processes import run_controller

    _check_armed(args)
    options = _realtime_options(args)
    stats = run_controller(
        _recording_config(args),  # type: ignore[arg-type]
        legs=args.legs,
        sync_master=args.sync_master,
        timeout_s=args.timeout_s,
        realtime=args.realtime,
        options=options,  # type: ignore[arg-type]
    )
    _print_stats(stats, args.stats_out)
    return EXIT_OK


def _add_emulate(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "emulate",
        help="the plant emulator (six drives) as its own process",
        description=(
            "Emulate the six drives on the configured bus: answer the NMT start, then every "
            "SYNC with feedback, advancing the plant one control period per SYNC. Same as "
            "the plant-emulator command."
        ),
    )
    _add_loop_arguments(parser)
    _add_process_arguments(parser)
    _add_record_argument(parser)
    _add_realtime_arguments(
        parser, flag_help="the drives keep their own clock: a missing SYNC trips their watchdog"
    )


def _run_emulate(args: argparse.Namespace) -> int:
    from hil.processes import serve_emulator

    options = _realtime_options(args)
    stats = serve_emulator(
        _recording_config(args),  # type: ignore[arg-type]
        timeout_s=args.timeout_s,
        realtime=args.realtime,
        options=options,  # type: ignore[arg-type]
    )
    _print_stats(stats, args.stats_out)
    return EXIT_OK


def _controller_key_value(text: str) -> tuple[str, str, object]:
    """'pid.Kd=4500' -> ('pid', 'Kd', 4500.0)."""
    name, dot, rest = text.partition(".")
    if not dot or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not CONTROLLER.KEY=VALUE")
    key, value = _key_value(rest)
    return name.strip(), key, value


def _add_compare(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from hil.compare import CONTROLLERS

    parser = subparsers.add_parser(
        "compare",
        help="every controller over the same loop in lock-step, against Table 2 (and beyond)",
        description=(
            "Run fafs, as, ccc and pid on the paper's trajectory in lock-step over the bus and "
            "write results.json, table2.md, report.md, stats.json and Figs. 2-9 to --out; "
            "with --beyond also DIR/beyond/ (payload, noise, frame loss, control rate)."
        ),
        conflict_handler="resolve",  # --controller and --set below take compare's meaning
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument(
        "--beyond", action="store_true", help="also the beyond-paper scenarios (DIR/beyond)"
    )
    parser.add_argument(
        "--record", action="store_true", help="write each run's MCAP log to DIR/logs/<run>.mcap"
    )
    parser.add_argument(
        "--jobs", type=int, default=None, metavar="N", help="worker processes (default: CPUs)"
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    _add_loop_arguments(parser)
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
    from pathlib import Path

    from hil.compare import default_jobs, run_compare

    args.controller, args.controller_config = "fafs", []  # per run below
    controllers = [n.strip() for n in args.compare_controllers.split(",") if n.strip()]
    configs: dict[str, dict[str, object]] = {}
    for name, key, value in args.compare_config:
        configs.setdefault(name, {})[key] = value
    result = run_compare(
        _loop_config(args),  # type: ignore[arg-type]
        Path(args.out),
        controllers=controllers,
        configs=configs,
        beyond=args.beyond,
        plots=not args.no_plots,
        jobs=args.jobs if args.jobs is not None else default_jobs(),
        progress=lambda line: print(f"  ran {line}", flush=True),
        record=args.record,
    )
    print((Path(args.out) / "report.md").read_text(encoding="utf-8"))
    print(f"wrote {len(result.files)} files to {args.out}; wall time {result.wall_s:.1f} s")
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
        type=int,
        default=50,
        metavar="N",
        help="print at most N differences (all are counted; default 50, 0: all)",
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
    from hil.lockstep import BusConfig
    from hil.replay import replay_onto_bus, select_frames

    if args.channel is None:
        raise HilError("replay --onto-bus: give the bus with --channel (e.g. vcan0)")
    # the log holds command frames (controlwords, forces): onto a real rig they move drives
    _check_armed(args)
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
    from hil.replay import import_log, read_log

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
    from hil.replay import check_dbc, export_log, replay_against_controller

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


_Adder = Callable[["argparse._SubParsersAction[argparse.ArgumentParser]"], None]
_COMMANDS: dict[str, tuple[_Adder, Callable[[argparse.Namespace], int]]] = {
    "busload": (_add_busload, _run_busload),
    "demo": (_add_demo, _run_demo),
    "run": (_add_run, _run_run),
    "emulate": (_add_emulate, _run_emulate),
    "compare": (_add_compare, _run_compare),
    "replay": (_add_replay, _run_replay),
}


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="hil", description="Stewart platform hardware-in-the-loop bridge over CAN."
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for adder, _ in _COMMANDS.values():
        adder(subparsers)
    return parser.parse_args(argv)


class Terminated(SystemExit):
    """SIGTERM, raised in the main thread so that ``finally:`` blocks (the recorder) run."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated(EXIT_SIGTERM)


def _on_sigint(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil``; returns the exit status."""
    args = _parse_args(argv)
    _, run = _COMMANDS[args.command]
    old = _install_signal_handlers() if args.command in SIGNAL_HANDLED else {}
    try:
        return run(args)
    except LogDamagedError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_PROBLEM
    except (HilError, PlantError) as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted (SIGINT)", file=sys.stderr)
        return EXIT_SIGINT
    except Terminated:
        print(f"hil {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_SIGTERM
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]


if __name__ == "__main__":
    sys.exit(main())
