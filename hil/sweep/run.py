"""``hil sweep``: a campaign's cases through the engine into the results table, then the report.

:func:`run_sweep` expands the campaign (:mod:`hil.sweep.cases`), checks every case's run
configuration before the cluster starts (a refused one names the case), skips the cases a resumed
``DIR`` holds, runs the others on the Dask cluster (:mod:`hil.sweep.engine`) with a progress bar
(:mod:`hil.progress`), writes ``results.parquet`` and ``report.md`` and the plots
(:mod:`hil.sweep.report`). :func:`run_one` reruns one case alone, in this process, with its MCAP
log and figures: the same :class:`~hil.runs.case.CaseSpec`, hence the same metrics bit for bit.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.platform.errors import PlantError
from hil.progress import Progress
from hil.runs.case import CaseSpec, empty_row, loop_config, run_case, run_case_row
from hil.sweep.campaign import Campaign
from hil.sweep.cases import Case, expand
from hil.sweep.results import ResultStore, case_row, columns, write_parquet


@dataclass
class SweepResult:
    cases: int  # in the campaign
    ran: int  # this time
    skipped: int  # held by a resumed DIR
    errors: list[str]  # case ids that raised (or whose task Dask gave up on)
    wall_s: float
    files: list[Path] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)


def profile_rate(campaign: Campaign) -> float:
    from hil.protocol.profiles import load_profile

    return float(load_profile(campaign.profile).rate_hz)


def _shape(spec: CaseSpec) -> tuple[Any, ...]:
    """What a case's run configuration is checked for, but its drawn values and its seeds."""
    faults = None if spec.faults is None else {k: v for k, v in spec.faults.items() if k != "seed"}
    return (
        spec.controller,
        repr(sorted(spec.settings.items())),
        spec.rate_hz,
        spec.trajectory,
        repr(faults),
        spec.frame_loss > 0,
        spec.noise > 0,
        spec.payload > 0,
        spec.mismatch != 0,
    )


def check_cases(cases: Sequence[Case]) -> None:
    """The campaign's run configurations, checked before anything runs: one case of each kind
    (law and settings, rate, trajectory, fault plan, which conditions it has) and the cases with
    the extreme payload, mismatch, noise and loss; a refusal names the case (the bus budget of a
    rate, a payload beyond the parameter file's range, a fault cycle past the run...). The axes'
    own ranges were checked with the file."""
    from hil.runs.lockstep import prepare

    chosen: dict[tuple[Any, ...], Case] = {}
    for case in cases:
        chosen.setdefault(_shape(case.spec), case)
    extremes = (
        [
            max(cases, key=lambda c: c.spec.payload),
            max(cases, key=lambda c: c.spec.mismatch),
            min(cases, key=lambda c: c.spec.mismatch),
            max(cases, key=lambda c: c.spec.noise),
            max(cases, key=lambda c: c.spec.frame_loss),
        ]
        if cases
        else []
    )
    prepared: set[tuple[Any, ...]] = set()
    for case in [*chosen.values(), *extremes]:
        spec = case.spec
        try:
            cfg = loop_config(spec)
            key = (spec.controller, spec.rate_hz, spec.trajectory)
            if key not in prepared:  # the bus budget and the trajectory's stroke
                prepared.add(key)
                prepare(cfg)
        except (ConfigError, PlantError) as exc:  # a payload beyond the parameter file's range
            raise ConfigError(f"case {case.case_id}: {exc}") from None


MODEL_BASED_COST = 4
"""A-S's cost per cycle against the model-free laws' (six replicas of the centralized law:
24 s against 6 s for a 6 s run, README "The four controllers")."""


def cost(spec: CaseSpec, profile_rate_hz: float) -> int:
    """A case's expected cost, in cycles (x 4 for A-S): its priority on the cluster."""
    rate = spec.rate_hz if spec.rate_hz is not None else profile_rate_hz
    factor = MODEL_BASED_COST if spec.controller == "as" else 1
    return int(spec.duration_s * rate * factor)


def find_case(cases: Sequence[Case], case_id: str) -> Case:
    for case in cases:
        if case.case_id == case_id:
            return case
    example = cases[0].case_id if cases else "CONTROLLER/seed=0"
    raise ConfigError(
        f"--case {case_id!r}: no such case in the campaign ({len(cases)} cases; ids look like "
        f"{example!r}, the case_id column of results.parquet)"
    )


def run_sweep(
    campaign: Campaign,
    out_dir: Path,
    *,
    base_dir: Path | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    quiet: bool = False,
    plots: bool = True,
    task: Callable[[CaseSpec], dict[str, Any]] = run_case_row,
    progress_line: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run ``campaign`` into ``out_dir``; ``task`` is the workers' function (tests)."""
    from hil.sweep.engine import failed_row, open_client, run_tasks
    from hil.sweep.report import write_report

    t0 = time.perf_counter()
    cases = expand(campaign, base_dir)
    check_cases(cases)
    rate = profile_rate(campaign)
    store = ResultStore(out_dir, campaign, resume=resume)
    by_id = {c.case_id: c for c in cases}
    errors: list[str] = []
    try:
        done = store.done(cases)
        todo = [c for c in cases if c.case_id not in done]
        if todo:
            with (
                open_client(scheduler, workers) as client,
                Progress(len(todo), "sweep", "case", quiet=quiet) as bar,
            ):
                store.start()

                def on_done(key: str, result: Any, exc: BaseException | None) -> None:
                    case = by_id[key]
                    row = result if exc is None else failed_row(key, exc, _template(case.spec))
                    if row.get("status") == "error":
                        errors.append(key)
                    store.add(case_row(case, row, rate))
                    bar.update()
                    if progress_line is not None:
                        progress_line(key)

                run_tasks(
                    client,
                    task,
                    [(c.case_id, c.spec) for c in todo],
                    on_done,
                    prefix=f"case-{campaign.name}",
                    priorities=[cost(c.spec, rate) for c in todo],
                )
        files = [store.write_table(cases)]
    finally:
        store.close()
    rows = [store.rows[c.case_id] for c in cases if c.case_id in store.rows]
    wall = time.perf_counter() - t0
    files += write_report(campaign, rows, out_dir, plots=plots, wall_s=wall)
    return SweepResult(len(cases), len(todo), len(done), errors, wall, files, rows)


def _template(spec: CaseSpec) -> Callable[[str], dict[str, Any]]:
    return lambda _key: empty_row(spec)


def run_one(
    campaign: Campaign,
    case_id: str,
    out_dir: Path,
    *,
    base_dir: Path | None = None,
    plots: bool = True,
) -> tuple[dict[str, Any], list[Path]]:
    """Rerun one case alone with its MCAP log (``DIR/case.mcap``) and figures; its row is also
    ``DIR/case.json`` and ``DIR/case.parquet`` (the campaign table's columns)."""
    cases = expand(campaign, base_dir)
    case = find_case(cases, case_id)
    check_cases([case])
    out_dir.mkdir(parents=True, exist_ok=True)
    result = run_case(case.spec, record_path=out_dir / "case.mcap", keep_log=True)
    row = case_row(case, result.row, profile_rate(campaign))
    files = [out_dir / "case.mcap"]
    path = out_dir / "case.json"
    path.write_text(json.dumps(row, indent=2) + "\n", encoding="utf-8")
    files.append(path)
    files.append(write_parquet([row], columns(campaign), out_dir / "case.parquet"))
    if plots and result.log is not None and len(result.log.t_s) > 1:
        from hil.analysis.plots import write_figures

        files += write_figures({case.controller: result.log}, out_dir)
    return row, files
