"""The ``hil`` command line (also ``python -m hil``; ``plant-emulator`` is ``hil emulate``).

One module per subcommand (:mod:`hil.cli.busload`, :mod:`hil.cli.loop` for ``demo``, ``run`` and
``emulate``, :mod:`hil.cli.compare`, :mod:`hil.cli.replay`, :mod:`hil.cli.sweep`), what they
share in :mod:`hil.cli.common`, and the parser, signals and failure rule in :mod:`hil.cli.program`.
Subcommands register in :data:`hil.cli.program._COMMANDS` (name -> (adder, runner)); a new one
needs an ``_add_<name>(subparsers)`` that declares its options and a ``_run_<name>(args) -> int``.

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

from hil.cli.common import EXIT_OK, EXIT_PROBLEM, EXIT_SIGINT, EXIT_SIGTERM, EXIT_USAGE, UsageError
from hil.cli.program import main

__all__ = [
    "EXIT_OK",
    "EXIT_PROBLEM",
    "EXIT_SIGINT",
    "EXIT_SIGTERM",
    "EXIT_USAGE",
    "UsageError",
    "main",
]
