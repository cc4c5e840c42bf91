"""``hil sweep``: a validation campaign on a Dask cluster (local by default), or one case again."""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.cli.common import EXIT_OK, _check_output_dir, _failed, _positive_int
from hil.errors import ConfigError


def _add_sweep(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sweep",
        help="a validation campaign: every case of CAMPAIGN.toml as a lock-step run on Dask",
        description=(
            "Run every case of a campaign file (controllers x axes x seeds) as a lock-step run on "
            "a Dask cluster: a LocalCluster with one worker process per core, or --scheduler. "
            "DIR gets results.parquet (one row per case), cases.jsonl (rows as they finish: "
            "--resume goes on from it), report.md and plots/. A case that raises is a row with "
            "its traceback (exit status 1 at the end); a trip is a result. --case ID reruns one "
            "case alone, with its MCAP log and figures."
        ),
    )
    parser.add_argument("campaign", metavar="CAMPAIGN.toml", help="the campaign file")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument(
        "--quick", action="store_true", help="the campaign's [quick] variant (fewer cases)"
    )
    parser.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="an existing Dask scheduler (default: a LocalCluster on 127.0.0.1)",
    )
    parser.add_argument(
        "--workers",
        type=_positive_int,
        metavar="N",
        help="worker processes of the local cluster, >= 1 (default: one per core)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="go on with DIR: skip the cases it holds"
    )
    parser.add_argument(
        "--case",
        metavar="ID",
        help="rerun this case alone (log and figures; with --quick if the campaign had it)",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or lines")


def _run_sweep(args: argparse.Namespace) -> int:
    from hil.sweep.campaign import load_campaign
    from hil.sweep.run import run_one, run_sweep

    if args.scheduler is not None and args.workers is not None:
        raise ConfigError("--workers is for the local cluster: a --scheduler has its own workers")
    if args.case is not None and (args.resume or args.scheduler or args.workers):
        raise ConfigError("--case runs one case here: without --resume, --scheduler, --workers")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise ConfigError(
            f"--scheduler {args.scheduler!r}: must be an address like tcp://127.0.0.1:8786"
        )
    out_dir = _check_output_dir(args.out)
    campaign = load_campaign(args.campaign, quick=args.quick)
    base_dir = Path(args.campaign).parent
    if args.case is not None:
        row, files = run_one(
            campaign, args.case, out_dir, base_dir=base_dir, plots=not args.no_plots
        )
        print(
            f"case {row['case_id']}: {row['status']}"
            + (f" ({row['trip_reason']})" if row["trip_reason"] else "")
        )
        for metric in campaign.metrics:
            print(f"  {metric} = {row[metric]!r}")
        print(f"wrote {len(files)} files to {args.out}; wall time {row['wall_s']:.1f} s")
        if row["status"] != "ok":
            return _failed(args, f"case {row['case_id']}: {row['status']}: {row['trip_reason']}")
        return EXIT_OK
    result = run_sweep(
        campaign,
        out_dir,
        base_dir=base_dir,
        scheduler=args.scheduler,
        workers=args.workers,
        resume=args.resume,
        quiet=args.quiet,
        plots=not args.no_plots,
    )
    print((out_dir / "report.md").read_text(encoding="utf-8"))
    print(
        f"{result.cases} cases: ran {result.ran}, held by --resume {result.skipped}; wrote "
        f"{len(result.files)} files to {args.out}; wall time {result.wall_s:.1f} s"
    )
    if result.errors:
        more = f" (and {len(result.errors) - 1} more)" if len(result.errors) > 1 else ""
        return _failed(
            args,
            f"case {result.errors[0]} raised{more}; the tracebacks are in "
            f"{out_dir / 'results.parquet'} (column error); the rest of the campaign is written",
        )
    return EXIT_OK
