"""``hil replay``: a recorded log onto a bus, against the controller offline, exported or
imported."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hil.cli.common import (
    EXIT_OK,
    EXIT_PROBLEM,
    _add_bus_arguments,
    _bus_config,
    _check_output_file,
    _count,
    _key_value,
    _positive_float,
)
from hil.errors import ConfigError, HilError, LogDamagedError
from hil.progress import Progress
from hil.protocol.codec import Protocol

EXPORT_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".mf4", ".trc")
"""The python-can formats ``replay --export`` writes (:data:`hil.logs.log_formats.EXPORT_SUFFIXES`,
repeated here so that ``--help`` does not import python-can's writers)."""


def _add_replay(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="read a recorded run: against the controller, onto a bus, export, import",
        description=(
            "Read an MCAP log of a run (hil demo's run.mcap). --against-controller: feed the "
            "logged drive frames to a fresh controller in lock-step and report every command "
            "frame that differs from the logged one (exit status 1 on any difference). "
            "--export OUT.{log,asc,blf,csv,mf4,trc}: write the raw frames with python-can's "
            "writers (MF4 needs asammdf: pip install 'stewart-hil[mf4]'). "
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
        "--export", metavar="OUT", help="write the raw frames (.log .asc .blf .csv .mf4 .trc)"
    )
    parser.add_argument(
        "--import", dest="import_to", metavar="OUT.mcap", help="convert a python-can log to MCAP"
    )
    onto = parser.add_argument_group("onto a bus")
    onto.add_argument(
        "--onto-bus",
        action="store_true",
        help="send the logged frames on the bus (bus arguments below) with their logged timing",
    )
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
    parser.add_argument(
        "--quiet", action="store_true", help="no progress and no summary table (--onto-bus)"
    )
    onto.add_argument(
        "--arm",
        action="store_true",
        help=(
            "allow sending onto a real interface (anything but virtual and vcan): the logged "
            "command frames would command the drives on it"
        ),
    )
    _add_bus_arguments(
        parser,
        channel_help="with --onto-bus: python-can channel, needed (e.g. vcan0, can0, "
        "PCAN_USBBUS1; or from python-can's configuration)",
    )


def _names(text: str | None) -> list[str] | None:
    return None if text is None else [n.strip() for n in text.split(",") if n.strip()]


def _replay_onto_bus(args: argparse.Namespace, frames: list[Any]) -> None:
    from hil.logs.onto_bus import replay_onto_bus, select_frames

    chosen = select_frames(
        frames,
        Protocol.load(),
        senders=_names(args.only_senders),
        messages=_names(args.only_messages),
    )
    fd = any(msg.is_fd for _, msg in chosen)
    speed = None if args.as_fast_as_possible else args.speed
    bar = Progress(len(chosen), "replay", "frame", quiet=args.quiet)

    def counted() -> Iterator[Any]:  # the bar moves as each frame is handed over to be sent
        for item in chosen:
            yield item
            bar.update()

    with _bus_config(args).open(fd=fd) as bus, bar:
        sent = replay_onto_bus(counted(), bus, speed=speed)
    timing = "as fast as possible" if speed is None else f"at speed {speed:g}"
    print(f"sent {sent} of {len(frames)} frames onto {args.interface} {args.channel} {timing}")
    if not args.quiet:
        print(bar.summary())


def _run_replay(args: argparse.Namespace) -> int:
    from hil.logs.log_formats import format_problem, import_log
    from hil.logs.log_read import read_log

    if args.export and (problem := format_problem(args.export, "--export", EXPORT_SUFFIXES)):
        raise ConfigError(problem)
    mf4_source = args.import_to and Path(args.log).suffix.lower() == ".mf4"
    if mf4_source and (problem := format_problem(args.log, "replay LOG", (".mf4",))):
        raise ConfigError(problem)
    _check_output_file(args.export, "--export")
    _check_output_file(args.import_to, "--import")
    if args.onto_bus:
        from hil.bus.arming import check_arming

        # the log holds command frames (controlwords, forces): onto a real rig they move drives
        check_arming(args.interface, args.channel, armed=args.arm)
        if args.channel is None:
            raise HilError(
                "replay --onto-bus: give the bus with --channel (e.g. vcan0), or in python-can's "
                "configuration (CAN_CHANNEL, ~/.canrc)"
            )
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
    from hil.logs.log_formats import export_log
    from hil.logs.replay import check_dbc, replay_against_controller

    status = EXIT_OK
    buses = sorted({bus for bus, _ in contents.frames})
    print(f"{args.log}: {len(contents.frames)} frames read (buses: {', '.join(buses) or '-'})")
    if args.export:
        count = export_log(contents.frames, args.export)
        left_out = len(contents.frames) - count
        note = f" ({left_out} error frames left out: TRC has none python-can reads)"
        note = note if left_out else ""
        print(f"exported {count} frames to {args.export}{note}")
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
