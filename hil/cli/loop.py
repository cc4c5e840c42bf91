"""The subcommands that close the loop: ``hil demo``, ``hil run`` (the controller as a process)
and ``hil emulate`` (the six emulated drives as a process; also ``plant-emulator``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.cli.common import (
    EXIT_OK,
    _add_arm_argument,
    _add_loop_arguments,
    _add_process_arguments,
    _add_realtime_arguments,
    _add_record_argument,
    _check_bus,
    _check_output_dir,
    _check_output_file,
    _failed,
    _legs,
    _loop_config,
    _profile,
    _realtime_options,
)
from hil.errors import RunError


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
    _add_foxglove_argument(parser)
    parser.add_argument(
        "--quiet", action="store_true", help="no progress and no summary table: only the report"
    )


def _add_foxglove_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--foxglove",
        metavar="[HOST:]PORT",
        default=None,
        help="serve the log's channels live over Foxglove's WebSocket protocol (loopback "
        "unless HOST is given; e.g. 8765: open ws://127.0.0.1:8765 in Foxglove)",
    )


def _foxglove_endpoint(args: argparse.Namespace) -> tuple[str, int] | None:
    """``--foxglove`` checked before anything is created (None without the option)."""
    if args.foxglove is None:
        return None
    from hil.logs.foxglove_live import parse_endpoint

    return parse_endpoint(args.foxglove)


def _run_demo(args: argparse.Namespace) -> int:
    from hil.runs.demo import run_demo

    endpoint = _foxglove_endpoint(args)
    out_dir = _check_output_dir(args.out)
    options = _realtime_options(args)
    cfg = _loop_config(args)
    _check_bus(args)
    out = run_demo(
        cfg,  # type: ignore[arg-type]
        out_dir,
        plots=not args.no_plots,
        realtime=options if args.realtime else None,  # type: ignore[arg-type]
        emulator=args.emulator,
        live=endpoint,
        quiet=args.quiet,
    )
    if not out["outcome"].ok:
        written = f" (written: results.json with the trip, the log, {len(out['figures'])} figures)"
        return _failed(args, out["outcome"], written)
    return EXIT_OK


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
    _add_foxglove_argument(parser)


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

    endpoint = _foxglove_endpoint(args)
    _check_process_outputs(args)
    options = _realtime_options(args)
    cfg = _recording_config(args)
    profile = _profile(args)
    _check_bus(args)
    try:
        stats = run_controller(
            cfg,  # type: ignore[arg-type]
            legs=args.legs,
            sync_master=args.sync_master,
            timeout_s=args.timeout_s,
            realtime=args.realtime,
            options=options,  # type: ignore[arg-type]
            live=endpoint,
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
    _check_bus(args, risk=IMPERSONATES_DRIVES)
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
