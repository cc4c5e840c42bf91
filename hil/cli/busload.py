"""``hil busload``: a profile's bus load against its budget."""

from __future__ import annotations

import argparse

from hil.cli.common import EXIT_OK, EXIT_PROBLEM, _add_profile_arguments
from hil.protocol.busload import bus_load, format_report
from hil.protocol.codec import Protocol
from hil.protocol.profiles import load_profile, shipped_profile_names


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
