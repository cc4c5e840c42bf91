"""``hil compare``: every controller over the same CAN loop in lock-step, against Table 2.

The paper's comparison (Section 4: its law, A-S control, PID; Table 2, Figs. 2-9), plus the
law of ref. [23] it extends (eqs. 16-17, ``ccc``), each run exactly as ``hil demo`` runs
``fafs``: the same trajectory, bus profile, rate, plant and start, in lock-step over the bus.

``DIR`` gets ``results.json`` (``hil demo``'s format, one entry per controller), ``table2.md``
(the paper's three columns and ours side by side, with ratios), ``report.md`` (the paper's
ordering checked on the numbers, what matches and what does not), ``stats.json`` (frame
counters and wall times per run) and ``fig2..fig9`` PNGs. With ``beyond=True``, ``DIR/beyond``
gets the same table for conditions the paper's simulation could not show:

- ``payload.md``: a payload of +50 % of the platform mass (inertia scaled alike, so the centre
  of mass stays put) on the plant only: unknown to every controller;
- ``noise.md``: Gaussian measurement noise in the drives, standard deviation = the wire
  resolution (1 um, 10 um/s), seeded;
- ``loss.md``: one frame in a thousand lost on the bus (seeded; SYNC exempt, see
  :class:`hil.runs.lockstep.FrameDropper`);
- ``rate.md``: the proposed controller at 1 kHz, 500 Hz and 250 Hz;

and ``results.json`` / ``stats.json`` for all of them. Runs are independent lock-step loops,
so they can run in worker processes (``jobs``) with identical results. The beyond-paper runs are
a small campaign (``hil/data/campaigns/beyond.toml``) run by ``hil sweep``'s engine on Dask
(:mod:`hil.sweep.beyond`, handed in as ``beyond``); the written files are
:mod:`hil.runs.compare_report`'s.

A run that does not end normally (a monitor trip, never active: :mod:`hil.runs.outcome`) is a result
too: it is reported as a row with the trip's reason, SYNC cycle and trajectory time (in
``report.md``, the beyond tables and ``results.json``'s ``"trip"``), its figures show it up to
the stop, and the rest of the comparison completes. Only runs that ended normally enter the
numeric tables and the paper's ordering (and a run whose trip came after the trajectory's end,
in the end-of-run stop). :attr:`CompareResult.failed` names the nominal runs
that did not end normally (``hil compare`` exits 1 then); a beyond-paper condition that stops
a run is what that condition measured (:attr:`CompareResult.beyond_failed`, exit status 0).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.controllers.base import ControllerConfigError, controller_names
from hil.errors import ConfigError
from hil.logs.runlog import RunLog
from hil.runs.compare_report import write_outputs
from hil.runs.lockstep import (
    BusConfig,
    LoopConfig,
    build_trajectory,
    make_controller,
    prepare,
    run_lockstep,
)
from hil.runs.outcome import Outcome, run_outcome

CONTROLLERS: tuple[str, ...] = ("fafs", "as", "ccc", "pid")
"""Compared controllers, in table order: the paper's three (fafs, A-S, PID) and ref. [23]."""
RATES_HZ = (1000.0, 500.0, 250.0)
RATE_CONTROLLERS = ("fafs", "as")
"""The rate study: the proposed controller (the issue's question), and A-S, whose Table 1
gain K_r = 2e5 N s/m turns out to need the fast loop."""
TABLE2_FROM_S = 1.0
"""Table 2's maximum errors are over t >= 1 s: a comparison needs runs at least that long."""


@dataclass(frozen=True)
class Scenario:
    """A beyond-paper condition: ``DIR/beyond/<key>.md``."""

    key: str
    title: str
    description: str


@dataclass
class Run:
    """One controller's run of one scenario."""

    name: str  # column name, e.g. "fafs" or "fafs@500Hz"
    controller: str
    table: dict[str, float]  # Table 2's rows; empty if the run ended before t = 1 s
    log: RunLog
    stats: dict[str, Any]
    wall_s: float
    outcome: Outcome

    @property
    def complete(self) -> bool:
        """Table 2's rows over the whole trajectory: a column of the numeric tables. The run
        ended normally, or its trip came only after the trajectory's end (during the end-of-run
        stop; it is reported as well)."""
        o = self.outcome
        after_the_end = (
            o.cycle is not None
            and o.active_cycle is not None
            and o.cycle - o.active_cycle >= self.stats.get("trajectory_cycles", math.inf)
        )
        return bool(self.table) and (o.ok or after_the_end)

    def entry(self) -> dict[str, Any]:
        """The run in ``results.json``: the rows it reached, and its ``"trip"`` if any."""
        return {**self.table, **({} if self.outcome.ok else {"trip": self.outcome.as_dict()})}


@dataclass
class CompareResult:
    runs: dict[str, Run]  # the nominal comparison, by controller
    beyond: dict[str, dict[str, Run]]  # scenario key -> column -> run
    wall_s: float
    files: list[Path]

    @property
    def failed(self) -> dict[str, Outcome]:
        """The nominal runs that did not end normally, by controller."""
        return {n: r.outcome for n, r in self.runs.items() if not r.outcome.ok}

    @property
    def beyond_failed(self) -> dict[str, Outcome]:
        """The beyond-paper runs that did not end normally, by ``scenario/column``."""
        return {
            f"{key}/{n}": r.outcome
            for key, runs in self.beyond.items()
            for n, r in runs.items()
            if not r.outcome.ok and not _is_nominal(r, self.runs)
        }


def _is_nominal(run: Run, nominal: Mapping[str, Run]) -> bool:
    """A rate-study column that is the nominal run itself (the nominal rate)."""
    same = nominal.get(run.controller)
    return same is not None and same.log is run.log


# --- running ------------------------------------------------------------------------------------
Done = tuple[RunLog, dict[str, Any], float, Outcome]
"""One run's log, statistics, wall time and how it ended."""
BeyondRunner = Callable[..., tuple[Sequence[Scenario], Mapping[str, Done]]]
"""``runner(base, controllers=, configs=, nominal_rate_hz=, jobs=, logs_dir=, progress=)`` ->
the scenarios and every beyond-paper run by key (``"<scenario>/<controller>"``, and
``"rate/<controller>@<rate>Hz"`` for the rate study but the nominal rate)."""


def _run_job(cfg: LoopConfig) -> Done:
    t0 = time.perf_counter()
    result = run_lockstep(cfg)
    outcome = run_outcome(
        result.stats, period_s=result.profile.period_s, start_s=build_trajectory(cfg).start_s
    )
    return result.log, result.stats, time.perf_counter() - t0, outcome


def _job_config(base: LoopConfig, controller: str, config: Mapping[str, object]) -> LoopConfig:
    return dataclasses.replace(
        base,
        controller=controller,
        controller_config=dict(config),
        bus=dataclasses.replace(base.bus),  # its own BusConfig: a fresh virtual channel each
        record_path=None,
    )


def _workers(base: LoopConfig, jobs: int) -> int:
    if base.bus.interface != "virtual" or base.bus.channel is not None:
        return 1  # runs on one named bus (e.g. vcan0) cannot share it: one after the other
    return max(1, jobs)


def _worker_logging() -> None:
    """A worker's log records (a trip's lifecycle transition) on stdout, as the parent's
    (hil.cli): stderr is for the line that says why the command failed."""
    import logging
    import sys

    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logging.getLogger().addHandler(handler)


def _progress_line(key: str, done: Done) -> str:
    _, _, wall, outcome = done
    return f"{key}: {wall:.1f} s" + ("" if outcome.ok else f"; {outcome}")


def run_all(
    jobs_list: Sequence[tuple[str, LoopConfig]],
    jobs: int,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Done]:
    """Run every ``(key, config)``; in ``jobs`` worker processes (spawned) when > 1."""
    out: dict[str, Done] = {}
    if jobs <= 1 or len(jobs_list) <= 1:
        for key, cfg in jobs_list:
            out[key] = _run_job(cfg)
            if progress is not None:
                progress(_progress_line(key, out[key]))
        return out
    ctx = multiprocessing.get_context("spawn")
    workers = min(jobs, len(jobs_list))
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_logging) as pool:
        futures = {key: pool.submit(_run_job, cfg) for key, cfg in jobs_list}
        try:
            for key, fut in futures.items():
                out[key] = fut.result()
                if progress is not None:
                    progress(_progress_line(key, out[key]))
        except BaseException:  # a signal or a failed run: do not start the runs still queued
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return out


def default_jobs() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def run_compare(
    base: LoopConfig,
    out_dir: Path,
    *,
    controllers: Sequence[str] = CONTROLLERS,
    configs: Mapping[str, Mapping[str, object]] | None = None,
    beyond: BeyondRunner | None = None,
    plots: bool = True,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
    record: bool = False,
) -> CompareResult:
    """Run the comparison (and with ``beyond``, the beyond-paper campaign through it); write
    every file; return them.

    With ``record`` every run also writes its MCAP log to ``DIR/logs/<run>.mcap``.
    """
    t0 = time.perf_counter()
    if not base.duration_s >= TABLE2_FROM_S:
        raise ConfigError(
            f"--duration-s {base.duration_s:g} is below {TABLE2_FROM_S:g} s: the "
            f"comparison is Table 2, whose errors start at t = {TABLE2_FROM_S:g} s (the paper "
            "runs 6 s; hil demo runs shorter ones)"
        )
    if jobs < 1:
        raise ConfigError(f"jobs: value {jobs} must be >= 1")
    known = set(controller_names())
    for name in controllers:
        if name not in known:
            raise ControllerConfigError(
                f"controller {name!r} is not known (known: {', '.join(sorted(known))})"
            )
    configs = configs or {}
    strays = sorted(set(configs) - set(controllers))
    if strays:
        raise ConfigError(
            f"--set {strays[0]}.KEY: controller {strays[0]!r} is not in the comparison "
            f"(--controller {','.join(controllers)})"
        )
    setup = prepare(base)  # validates the configuration (bus budget included) before any run
    for name in controllers:  # each controller's settings, before any run
        make_controller(setup, _job_config(base, name, configs.get(name, {})))
    nominal_rate = setup.profile.rate_hz
    if beyond is not None:  # the rates over the bus budget, before anything runs
        for rate in RATES_HZ:
            prepare(dataclasses.replace(base, rate_hz=rate, bus=BusConfig()))
    jobs_list = [
        (f"nominal/{name}", _job_config(base, name, configs.get(name, {}))) for name in controllers
    ]
    logs = out_dir / "logs" if record else None
    if logs is not None:
        jobs_list = [
            (key, dataclasses.replace(cfg, record_path=logs / (key.replace("/", "-") + ".mcap")))
            for key, cfg in jobs_list
        ]
    # the slow ones (A-S: six replicas of a model-based law) first, for the worker pool
    jobs_list.sort(key=lambda kv: kv[1].controller != "as")
    done = dict(run_all(jobs_list, _workers(base, jobs), progress))
    scenarios: Sequence[Scenario] = ()
    if beyond is not None:
        scenarios, beyond_done = beyond(
            base,
            controllers=controllers,
            configs=configs,
            nominal_rate_hz=nominal_rate,
            jobs=_workers(base, jobs),
            logs_dir=logs,
            progress=progress,
        )
        done.update(beyond_done)

    def run_of(key: str, column: str, controller: str) -> Run:
        log, stats, wall, outcome = done[key]
        reached = len(log.t_s) > 0 and log.t_s[-1] >= TABLE2_FROM_S - 1e-12
        table = log.table2(TABLE2_FROM_S) if reached else {}
        return Run(column, controller, table, log, stats, wall, outcome)

    runs = {n: run_of(f"nominal/{n}", n, n) for n in controllers}
    beyond_runs: dict[str, dict[str, Run]] = {}
    for sc in scenarios:
        beyond_runs[sc.key] = {n: run_of(f"{sc.key}/{n}", n, n) for n in controllers}
    if beyond is not None:
        for name in RATE_CONTROLLERS:
            rate_runs: dict[str, Run] = {}
            for rate in RATES_HZ:
                column = f"{name}@{rate:g}Hz"
                key = f"rate/{column}"
                if key in done:
                    rate_runs[column] = run_of(key, column, name)
                elif name in runs:
                    nominal = runs[name]
                    rate_runs[column] = dataclasses.replace(nominal, name=column)
            beyond_runs["rate" if name == "fafs" else f"rate_{name}"] = rate_runs
    wall = time.perf_counter() - t0
    files = write_outputs(
        out_dir, base, setup.profile.name, nominal_rate, runs, beyond_runs, scenarios, plots, wall
    )
    return CompareResult(runs, beyond_runs, time.perf_counter() - t0, files)
