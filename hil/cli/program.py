"""The ``hil`` parser, its subcommand registry, signal handling and the one-line failure rule
(the package doc, :mod:`hil.cli`, has the exit status)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

import can

from hil.bus.config import check_against_profile, resolve_bus_arguments
from hil.cli.busload import _add_busload, _run_busload
from hil.cli.common import (
    EXIT_OK,
    EXIT_PROBLEM,
    EXIT_SIGINT,
    EXIT_SIGTERM,
    EXIT_USAGE,
    UsageError,
    _Parser,
    _profile,
)
from hil.cli.compare import _add_compare, _run_compare
from hil.cli.loop import (
    EMULATE_DESCRIPTION,
    _add_demo,
    _add_emulate,
    _add_emulate_arguments,
    _add_run,
    _run_demo,
    _run_emulate,
    _run_run,
)
from hil.cli.replay import _add_replay, _run_replay
from hil.cli.sweep import _add_sweep, _run_sweep
from hil.errors import HilError, LogDamagedError, RunError
from hil.platform.errors import PlantError

_Adder = Callable[["argparse._SubParsersAction[Any]"], None]  # subcommand parsers: _Parser
_COMMANDS: dict[str, tuple[_Adder, Callable[[argparse.Namespace], int]]] = {
    "busload": (_add_busload, _run_busload),
    "demo": (_add_demo, _run_demo),
    "run": (_add_run, _run_run),
    "emulate": (_add_emulate, _run_emulate),
    "compare": (_add_compare, _run_compare),
    "replay": (_add_replay, _run_replay),
    "sweep": (_add_sweep, _run_sweep),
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


def _opens_a_bus(args: argparse.Namespace) -> bool:
    """Whether the command takes python-can's bus options and needs them resolved now (``hil
    replay`` only with --onto-bus or --print-bus-config)."""
    if "can_config_context" not in args:
        return False
    return bool(getattr(args, "onto_bus", True) or args.print_bus_config)


def _profile_fd(args: argparse.Namespace) -> bool | None:
    """Whether the command's profile opens the bus in CAN FD mode (None: no profile, replay)."""
    if "rate_hz" not in args:
        return None
    return bool(_profile(args).fd or args.bus_options.fd)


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
        if _opens_a_bus(args):
            bus = resolve_bus_arguments(args)
            if args.print_bus_config:
                if "rate_hz" in args:  # the loop commands: the options against the profile
                    check_against_profile(bus, _profile(args))
                print(bus.describe(fd=_profile_fd(args)))
                return EXIT_OK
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
