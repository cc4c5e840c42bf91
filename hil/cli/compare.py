"""``hil compare``: every controller over the same trajectory, Table 2 side by side."""

from __future__ import annotations

import argparse

from hil.cli.common import (
    EXIT_OK,
    _add_arm_argument,
    _add_loop_arguments,
    _check_bus,
    _check_output_dir,
    _failed,
    _key_value,
    _loop_config,
    _positive_int,
)
from hil.errors import ConfigError
from hil.progress import Progress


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
            "with --beyond also DIR/beyond/ (payload, noise, frame loss, control rate: a small "
            "campaign on hil sweep's Dask engine). A run "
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
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress (bar, plain lines, the per-run lines) and no summary table",
    )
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
    from hil.sweep.beyond import run_beyond

    out_dir = _check_output_dir(args.out)
    controllers = [n.strip() for n in args.compare_controllers.split(",") if n.strip()]
    if not controllers:
        raise ConfigError(f"--controller {args.compare_controllers!r}: names no controller")
    configs: dict[str, dict[str, object]] = {}
    for name, key, value in args.compare_config:
        configs.setdefault(name, {})[key] = value
    cfg = _loop_config(args)  # the controller and its settings: per run
    _check_bus(args)
    # the nominal runs are known here; the beyond-paper campaign's count is not (no ETA then)
    bar = Progress(None if args.beyond else len(controllers), "compare", "run", quiet=args.quiet)

    def ran(line: str) -> None:
        bar.update()
        if not args.quiet:
            print(f"  ran {line}", flush=True)

    with bar:
        result = run_compare(
            cfg,  # type: ignore[arg-type]
            out_dir,
            controllers=controllers,
            configs=configs,
            beyond=run_beyond if args.beyond else None,
            plots=not args.no_plots,
            jobs=args.jobs if args.jobs is not None else default_jobs(),
            progress=ran,
            record=args.record,
        )
    print((out_dir / "report.md").read_text(encoding="utf-8"))
    for key, outcome in result.beyond_failed.items():  # results of their condition
        print(f"beyond: {key}: {outcome}")
    print(f"wrote {len(result.files)} files to {args.out}; wall time {result.wall_s:.1f} s")
    if not args.quiet:
        print(bar.summary())
    failed = result.failed
    if failed:
        name, outcome = next(iter(failed.items()))
        more = f" (and {len(failed) - 1} more runs)" if len(failed) > 1 else ""
        return _failed(args, f"run {name}: {outcome}{more}; the rest of the comparison is written")
    return EXIT_OK
