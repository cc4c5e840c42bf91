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
so they can run in worker processes (``jobs``) with identical results.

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
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.metrics import PAPER_TABLE2, ROWS, comparison_markdown, within_factor
from hil.controllers.base import ControllerConfigError, controller_names
from hil.errors import ConfigError
from hil.logs.runlog import RunLog
from hil.node.monitor import LOSSY_BUS
from hil.platform.params import PlatformParams, load_params
from hil.runs.lockstep import (
    LoopConfig,
    build_trajectory,
    make_controller,
    prepare,
    run_lockstep,
)
from hil.runs.outcome import Outcome, run_outcome

CONTROLLERS: tuple[str, ...] = ("fafs", "as", "ccc", "pid")
"""Compared controllers, in table order: the paper's three (fafs, A-S, PID) and ref. [23]."""
TITLES = {
    "fafs": "the proposed control (fafs)",
    "as": "A-S control",
    "ccc": "ref. [23]'s law (16)-(17) (ccc)",
    "pid": "PID",
}
PAYLOAD_FRACTION = 0.5
NOISE_SEED = 1
FRAME_LOSS = 1e-3
FRAME_LOSS_SEED = 1
RATES_HZ = (1000.0, 500.0, 250.0)
RATE_CONTROLLERS = ("fafs", "as")
"""The rate study: the proposed controller (the issue's question), and A-S, whose Table 1
gain K_r = 2e5 N s/m turns out to need the fast loop."""
ESTIMATE_TOLERANCE = 0.05
"""Target: A-S estimates within 5 % of the true masses at the end of the run."""
WELL_BELOW = 0.5
""""Well below" PID: at most this fraction of PID's value."""
PAPER_FACTOR = 2.0
SYNC_ROWS = tuple(f"eps{i}" for i in range(1, 7))
TABLE2_FROM_S = 1.0
"""Table 2's maximum errors are over t >= 1 s: a comparison needs runs at least that long."""


@dataclass(frozen=True)
class Scenario:
    key: str
    title: str
    description: str
    plant_overrides: Mapping[str, object] = field(default_factory=dict)
    frame_loss: float = 0.0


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


# --- scenarios ----------------------------------------------------------------------------------
def payload_overrides(params: PlatformParams, fraction: float = PAYLOAD_FRACTION) -> dict[str, Any]:
    """Plant overrides for a payload of ``fraction`` x the platform mass, distributed like the
    platform (its inertia scales alike; the centre of mass stays where the top joints are)."""
    scale = 1.0 + fraction
    return {
        "platform.mass_kg": params.platform_mass_kg * scale,
        "platform.inertia_kg_m2": (np.asarray(params.platform_inertia_kg_m2) * scale).tolist(),
    }


def noise_overrides(params: PlatformParams, seed: int = NOISE_SEED) -> dict[str, Any]:
    """Plant overrides: drive noise standard deviation = the wire resolution, seeded."""
    return {
        "drive.position_noise_m": params.drive.position_resolution_m,
        "drive.velocity_noise_m_s": params.drive.velocity_resolution_m_s,
        "drive.noise_seed": seed,
    }


def beyond_scenarios(params: PlatformParams) -> list[Scenario]:
    m = params.platform_mass_kg
    return [
        Scenario(
            "payload",
            f"payload +{PAYLOAD_FRACTION:.0%} of the platform mass, unknown to the controllers",
            f"The plant's platform is {m * (1 + PAYLOAD_FRACTION):.2f} kg instead of {m:.2f} kg "
            "(inertia scaled alike); every controller keeps its nominal configuration (PID's "
            "gravity preload, ccc's gains, A-S's initial estimate and model all assume "
            f"{m:.2f} kg or less).",
            payload_overrides(params),
        ),
        Scenario(
            "noise",
            "drive measurement noise at the wire resolution",
            "Gaussian noise on every drive's reported position and velocity, standard deviation "
            f"{params.drive.position_resolution_m:g} m and "
            f"{params.drive.velocity_resolution_m_s:g} m/s (the resolution the wire carries), "
            f"seed {NOISE_SEED}; then quantized as always.",
            noise_overrides(params),
        ),
        Scenario(
            "loss",
            "one frame in a thousand lost on the bus",
            f"Every cyclic frame but SYNC is lost with probability {FRAME_LOSS:g} (seed "
            f"{FRAME_LOSS_SEED}): no node receives it. A lost FEEDBACK leaves its leg unit "
            "without a command that cycle (the drive holds its last one), a lost UNIT/COMMAND "
            "frame makes the drive hold and the neighbours use the exchange they hold.",
            frame_loss=FRAME_LOSS,
        ),
    ]


# --- running ------------------------------------------------------------------------------------
Done = tuple[RunLog, dict[str, Any], float, Outcome]
"""One run's log, statistics, wall time and how it ended."""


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
    beyond: bool = False,
    plots: bool = True,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
    record: bool = False,
) -> CompareResult:
    """Run the comparison (and the beyond-paper scenarios); write every file; return them.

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
    params = load_params(base.params_path)
    nominal_rate = setup.profile.rate_hz
    jobs_list: list[tuple[str, LoopConfig]] = []
    for name in controllers:
        jobs_list.append((f"nominal/{name}", _job_config(base, name, configs.get(name, {}))))
    scenarios = beyond_scenarios(params) if beyond else []
    if beyond:
        for sc in scenarios:
            for name in controllers:
                cfg = _job_config(base, name, configs.get(name, {}))
                cfg = dataclasses.replace(
                    cfg,
                    plant_overrides=dict(sc.plant_overrides),
                    frame_loss=sc.frame_loss,
                    monitor={**cfg.monitor, **LOSSY_BUS} if sc.frame_loss else cfg.monitor,
                    frame_loss_seed=FRAME_LOSS_SEED,
                )
                jobs_list.append((f"{sc.key}/{name}", cfg))
        for name in RATE_CONTROLLERS:
            for rate in RATES_HZ:
                if math.isclose(rate, nominal_rate) and name in controllers:
                    continue  # the nominal run is this one
                cfg = dataclasses.replace(
                    _job_config(base, name, configs.get(name, {})), rate_hz=rate
                )
                prepare(cfg)  # refuse a rate over the bus budget before running anything
                jobs_list.append((f"rate/{name}@{rate:g}Hz", cfg))
    if record:
        logs = out_dir / "logs"
        jobs_list = [
            (key, dataclasses.replace(cfg, record_path=logs / (key.replace("/", "-") + ".mcap")))
            for key, cfg in jobs_list
        ]
    # the slow ones (A-S: six replicas of a model-based law) first, for the worker pool
    jobs_list.sort(key=lambda kv: kv[1].controller != "as")
    done = run_all(jobs_list, _workers(base, jobs), progress)

    def run_of(key: str, column: str, controller: str) -> Run:
        log, stats, wall, outcome = done[key]
        reached = len(log.t_s) > 0 and log.t_s[-1] >= TABLE2_FROM_S - 1e-12
        table = log.table2(TABLE2_FROM_S) if reached else {}
        return Run(column, controller, table, log, stats, wall, outcome)

    runs = {n: run_of(f"nominal/{n}", n, n) for n in controllers}
    beyond_runs: dict[str, dict[str, Run]] = {}
    for sc in scenarios:
        beyond_runs[sc.key] = {n: run_of(f"{sc.key}/{n}", n, n) for n in controllers}
    if beyond:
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


# --- analysis -----------------------------------------------------------------------------------
def sag_m(log: RunLog, t_from_s: float = 1.0) -> float:
    """Mean leg error dq over t >= t_from_s and all legs (positive: the legs lag / sag); NaN
    for a run that ended before ``t_from_s``."""
    late = log.dq[log.t_s >= t_from_s - 1e-12]
    return float(late.mean()) if late.size else float("nan")


def estimate_errors(log: RunLog) -> list[float] | None:
    """Relative error of each final estimate against the plant's truth."""
    if log.estimates is None or log.estimate_truth is None or len(log.estimates) == 0:
        return None
    return [float(v) for v in (log.estimates[-1] - log.estimate_truth) / log.estimate_truth]


def ordering(tables: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
    """The paper's ordering claims, checked row by row on ``tables``."""
    out: dict[str, Any] = {}
    if "pid" in tables:
        pid = tables["pid"]
        for n in ("fafs", "as", "ccc"):
            if n in tables:
                ratios = [tables[n][r] / pid[r] for r in SYNC_ROWS]
                out[f"{n}_sync_vs_pid"] = {
                    "below": sum(x < 1.0 for x in ratios),
                    "well_below": sum(x <= WELL_BELOW for x in ratios),
                    "max_ratio": max(ratios),
                    "mean_ratio": float(np.mean(ratios)),
                }
    if "fafs" in tables and "as" in tables:
        out["fafs_at_or_below_as_rows"] = sum(tables["fafs"][r] <= tables["as"][r] for r in ROWS)
    return out


def _fmt(x: float) -> str:
    return f"{x:.2g}" if abs(x) < 1e-3 else f"{x:.4f}"


def _tables(runs: Mapping[str, Run]) -> dict[str, dict[str, float]]:
    """Table 2 of the complete runs (:attr:`Run.complete`): the columns of a numeric table."""
    return {n: r.table for n, r in runs.items() if r.complete}


def _table_or_note(runs: Mapping[str, Run], paper_keys: Mapping[str, str] | None = None) -> str:
    tables = _tables(runs)
    if not tables:
        return "(no run covered the trajectory to its end: no table)"
    return comparison_markdown(tables, paper_keys)


def outcome_rows(runs: Mapping[str, Run]) -> str:
    """A table row per run that did not end normally: its trip's reason, SYNC cycle, time
    (its Table 2 rows are in the numeric tables only if the trip came after the trajectory)."""
    lines = [
        "| run | ended | SYNC cycle | t (s) | reason |",
        "|---|---|---|---|---|",
    ]
    for n, run in runs.items():
        o = run.outcome
        if o.ok:
            continue
        ended = "never active" if o.never_active else "trip"
        if run.complete:
            ended = "trip after the trajectory (its rows are in the table)"
        cycle = "-" if o.cycle is None else str(o.cycle)
        t_s = "-" if o.t_s is None else f"{o.t_s:.3f}"
        lines.append(f"| {n} | {ended} | {cycle} | {t_s} | {o.reason} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def report_markdown(
    runs: Mapping[str, Run],
    command: str,
    profile: str,
    rate_hz: float,
    wall_s: float,
    duration_s: float = 6.0,
) -> str:
    tables = _tables(runs)
    order = ordering(tables)
    stopped = outcome_rows(runs)
    lines = [
        "# Controller comparison against the paper's Table 2",
        "",
        f"`{command}`: profile {profile} at {rate_hz:g} Hz, lock-step over the bus, "
        f"{duration_s:.2f} s per run; maximum absolute errors for "
        f"t >= 1 s; wall time {wall_s:.1f} s in all.",
        "",
        _table_or_note(runs),
        "",
    ]
    if stopped:
        lines += [
            "## Runs that did not end normally",
            "",
            stopped,
            "",
        ]
    lines += [
        "## The paper's ordering, on our numbers",
        "",
    ]
    for n in ("fafs", "as", "ccc"):
        key = f"{n}_sync_vs_pid"
        if key in order:
            o = order[key]
            lines.append(
                f"- synchronization errors of {TITLES[n]} against PID's: below on {o['below']}/6 "
                f"rows, well below (<= {WELL_BELOW:g} x) on {o['well_below']}/6; ratio to PID "
                f"mean {o['mean_ratio']:.2f}, max {o['max_ratio']:.2f} "
                f"(the paper: {_paper_sync_ratio(n)})."
            )
    if not order:
        lines.append("- (the ordering needs PID and at least one of fafs, as, ccc in the run)")
    if "fafs_at_or_below_as_rows" in order:
        k = order["fafs_at_or_below_as_rows"]
        paper_k = sum(PAPER_TABLE2["fafs"][r] <= PAPER_TABLE2["as"][r] for r in ROWS)
        lines.append(
            f"- the proposed control at or below A-S: {k}/18 rows (the paper: {paper_k}/18)."
        )
    if "as" in tables:
        errs = estimate_errors(runs["as"].log)
        if errs is not None:
            log = runs["as"].log
            parts = ", ".join(
                f"{label.split(' (')[0]} {est:.2f} kg (true {true:.2f}, {100 * e:+.1f} %)"
                for label, est, true, e in zip(
                    log.estimate_labels or [],
                    log.estimates[-1],  # type: ignore[index]
                    log.estimate_truth,  # type: ignore[arg-type]
                    errs,
                    strict=True,
                )
            )
            ok = all(abs(e) <= ESTIMATE_TOLERANCE for e in errs)
            lines.append(
                f"- A-S estimates at t = {log.t_s[-1]:.2f} s: {parts}; within "
                f"{ESTIMATE_TOLERANCE:.0%} of the truth: {'yes' if ok else 'no'}."
            )
    lines += ["", "## What matches the paper and what does not", ""]
    for n, run in runs.items():
        if not run.complete:
            lines.append(f"- {TITLES.get(n, n)}: {run.outcome} (no Table 2).")
            continue
        paper = PAPER_TABLE2.get(n)
        sag = sag_m(run.log)
        if paper is None:
            lines.append(
                f"- {TITLES[n]}: not in the paper's Table 2. Mean leg error for t >= 1 s "
                f"{1000 * sag:.2f} mm (no gravity term in (16)-(17): the weight is carried by "
                "K_r r, so the legs sag; the error is common to all legs, hence small eps)."
            )
            continue
        misses = within_factor(run.table, paper, PAPER_FACTOR)
        ratios = [run.table[r] / paper[r] for r in ROWS]
        lines.append(
            f"- {TITLES[n]}: {18 - len(misses)}/18 rows within a factor {PAPER_FACTOR:g} of the "
            f"paper (median ratio {float(np.median(ratios)):.2f})"
            + (f"; outside: {', '.join(misses)}" if misses else "")
            + f". Mean leg error for t >= 1 s {1000 * sag:.2f} mm."
        )
    lines += ["", 'Why (from these numbers; README "Controller comparison" has the analysis):', ""]
    if "fafs" in tables:
        lines.append(
            f"- fafs: with Table 1's K^G = 300 N and D^G(0) = 200 N against a gravity share of "
            f"3250..4080 N per leg, the weight is carried by K_r_hat r: the legs sag "
            f"{1000 * sag_m(runs['fafs'].log):.2f} mm on average, all together (small eps). "
            "That is the size of the paper's errors."
        )
    if "as" in tables:
        as_ratio = float(np.median([runs["as"].table[r] / PAPER_TABLE2["as"][r] for r in ROWS]))
        paper_above_pid = sum(PAPER_TABLE2["as"][r] > PAPER_TABLE2["pid"][r] for r in ROWS)
        where = "far below" if as_ratio < 0.5 else "near" if as_ratio < 2 else "above"
        lines.append(
            f"- A-S: {where} the paper's A-S column (median ratio {as_ratio:.3f}). Its "
            "regressor is exact for the emulator (Y theta_true equals the plant's inverse "
            "dynamics, gravity included), the prediction error identifies the masses from the "
            "applied forces, and Table 1's K_r = 2e5 N s/m around that feedforward leaves "
            "little to correct. The paper's A-S errors lie above its own PID's on "
            f"{paper_above_pid}/18 rows, which this law with a converged exact model does not "
            "do; the paper's simulation must have differed (its regressor or adaptation)."
        )
    if "pid" in tables:
        lines.append(
            "- PID (Kd = 4.5e4, the demo's value): the gravity preload and Kp = 2e6 N/m hold the "
            "platform; the errors are the lag of a PD loop on a ramp (Kd q_dot / Kp, about "
            "4.5 mm at 0.2 m/s), different for each leg, hence PID's large eps."
        )
    return "\n".join(lines) + "\n"


def _paper_sync_ratio(name: str) -> str:
    paper = PAPER_TABLE2.get(name)
    if paper is None:
        return "not in Table 2"
    ratios = [paper[r] / PAPER_TABLE2["pid"][r] for r in SYNC_ROWS]
    return f"mean {float(np.mean(ratios)):.2f}, max {max(ratios):.2f}"


def _summary_vs_nominal(runs: Mapping[str, Run], nominal: Mapping[str, Run]) -> str:
    lines = [
        "| controller | max pose m (nominal) | max dq m (nominal) | max eps (nominal) "
        "| dq ratio | eps ratio |",
        "|---|---|---|---|---|---|",
    ]
    for n, run in runs.items():
        base = nominal.get(n) or nominal.get(run.controller)
        if not run.complete:
            lines.append(f"| {n} | {run.outcome} | - | - | - | - |")
            continue
        if base is not None and not base.complete:
            base = None
        t = run.table
        pose = max(t[r] for r in ("X", "Y", "Z"))
        dq = max(t[f"dq{i}"] for i in range(1, 7))
        eps = max(t[r] for r in SYNC_ROWS)
        if base is None:
            lines.append(f"| {n} | {_fmt(pose)} | {_fmt(dq)} | {_fmt(eps)} | - | - |")
            continue
        b = base.table
        bdq = max(b[f"dq{i}"] for i in range(1, 7))
        beps = max(b[r] for r in SYNC_ROWS)
        bpose = max(b[r] for r in ("X", "Y", "Z"))
        lines.append(
            f"| {n} | {_fmt(pose)} ({_fmt(bpose)}) | {_fmt(dq)} ({_fmt(bdq)}) | "
            f"{_fmt(eps)} ({_fmt(beps)}) | {dq / bdq:.2f} | {eps / beps:.2f} |"
        )
    return "\n".join(lines)


def _counters(run: Run) -> str:
    s = run.stats
    ports = s.get("ports", {})
    fb = sum(p.get("feedback_missing", 0) for p in ports.values())
    stale = sum(p.get("neighbour_stale", 0) for p in ports.values())
    held = sum(s.get("emulator_missing_commands", {}).values())
    clipped = sum(p.get("force_saturated", 0) for p in ports.values())
    parts = [
        f"commands clipped at the force limit {clipped}",
        f"frames lost {s.get('frames_dropped', 0)}",
        f"feedback missing {fb}",
        f"stale neighbour exchanges {stale}",
        f"commands held by drives {held}",
        f"counter gaps seen by the controller {s.get('lost_frames_controller', 0)}",
    ]
    if "ports_others_feedback_missing" in s:
        parts.append(
            f"other legs' feedback missing (A-S) {sum(s['ports_others_feedback_missing'].values())}"
        )
    if "estimate_replica_spread_rel" in s:
        spread = s["estimate_replica_spread_rel"]
        parts.append(
            f"A-S replicas' estimates apart by up to {100 * spread['max']:.2f} % "
            f"({100 * spread['max_after_1s']:.2f} % for t >= 1 s, {100 * spread['end']:.3f} % "
            "at the end)"
        )
    return ", ".join(parts)


def beyond_markdown(
    title: str,
    description: str,
    runs: Mapping[str, Run],
    nominal: Mapping[str, Run],
    paper_keys: Mapping[str, str] | None = None,
) -> str:
    stopped = outcome_rows(runs)
    lines = [
        f"# Beyond the paper: {title}",
        "",
        description,
        "",
        "Maximum absolute errors for t >= 1 s, against the paper's (nominal) Table 2:",
        "",
        _table_or_note(runs, paper_keys),
        "",
    ]
    if stopped:
        lines += ["Runs that did not end normally:", "", stopped, ""]
    lines += [
        "Against our nominal runs (worst row of each group; nominal in parentheses):",
        "",
        _summary_vs_nominal(runs, nominal),
        "",
    ]
    for n, run in runs.items():
        extra = [] if run.outcome.ok else [str(run.outcome)]
        sag = sag_m(run.log)
        if not math.isnan(sag):
            extra.append(f"mean leg error {1000 * sag:.2f} mm")
        extra.append(_counters(run))
        errs = estimate_errors(run.log)
        if errs is not None and run.log.estimates is not None:
            est = ", ".join(
                f"{v:.2f} ({100 * e:+.1f} %)"
                for v, e in zip(run.log.estimates[-1], errs, strict=True)
            )
            extra.append(f"final estimates [m_p, m_u, m_l] {est} kg")
        lines.append(f"- {n}: " + "; ".join(extra) + ".")
    return "\n".join(lines) + "\n"


# --- output -------------------------------------------------------------------------------------
def _json(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data, indent=2, default=str) + "\n", encoding="utf-8")
    return path


def _stats_entry(run: Run) -> dict[str, Any]:
    return {**run.stats, "wall_s": round(run.wall_s, 3), "controller": run.controller}


def write_outputs(
    out_dir: Path,
    base: LoopConfig,
    profile: str,
    rate_hz: float,
    runs: Mapping[str, Run],
    beyond: Mapping[str, Mapping[str, Run]],
    scenarios: Sequence[Scenario],
    plots: bool,
    wall_s: float,
) -> list[Path]:
    from hil.analysis.plots import write_estimates_figure, write_figures

    out_dir.mkdir(parents=True, exist_ok=True)
    files = [
        _json(out_dir / "results.json", {n: r.entry() for n, r in runs.items()}),
        _json(out_dir / "stats.json", {n: _stats_entry(r) for n, r in runs.items()}),
    ]
    md = _table_or_note(runs)
    stopped = outcome_rows(runs)
    if stopped:
        md += "\n\nRuns that did not end normally:\n\n" + stopped
    (out_dir / "table2.md").write_text(md + "\n", encoding="utf-8")
    files.append(out_dir / "table2.md")
    command = f"hil compare --duration-s {base.duration_s:g}" + (" --beyond" if beyond else "")
    (out_dir / "report.md").write_text(
        report_markdown(runs, command, profile, rate_hz, wall_s, base.duration_s),
        encoding="utf-8",
    )
    files.append(out_dir / "report.md")
    drawn = {n: r.log for n, r in runs.items() if len(r.log.t_s) > 1}  # up to a trip too
    if plots and drawn:
        files += write_figures(drawn, out_dir)
    if beyond:
        bdir = out_dir / "beyond"
        bdir.mkdir(exist_ok=True)
        files.append(
            _json(
                bdir / "results.json",
                {k: {n: r.entry() for n, r in v.items()} for k, v in beyond.items()},
            )
        )
        files.append(
            _json(
                bdir / "stats.json",
                {k: {n: _stats_entry(r) for n, r in v.items()} for k, v in beyond.items()},
            )
        )
        for sc in scenarios:
            path = bdir / f"{sc.key}.md"
            path.write_text(beyond_markdown(sc.title, sc.description, beyond[sc.key], runs))
            files.append(path)
        if "rate" in beyond:
            path = bdir / "rate.md"
            text = ""
            for key, name, what in (
                ("rate", "fafs", "the control rate of the proposed controller"),
                ("rate_as", "as", "the control rate of A-S control (not asked by the paper)"),
            ):
                rate_runs = beyond.get(key, {})
                if not rate_runs:
                    continue
                text += beyond_markdown(
                    what,
                    f"{name} with Table 1's gains on the same profile at 1 kHz, 500 Hz and 250 Hz "
                    "(FD schedule: a command acts one period after its feedback; fafs's "
                    "neighbour terms are one period old).",
                    rate_runs,
                    {n: runs[name] for n in rate_runs} if name in runs else {},
                    {n: name for n in rate_runs},
                )
                text += "\n"
            path.write_text(text)
            files.append(path)
        payload_as = beyond.get("payload", {}).get("as")
        if plots and payload_as is not None and len(payload_as.log.t_s) > 1:
            files.append(
                write_estimates_figure(
                    beyond["payload"]["as"].log,
                    "as, payload",
                    bdir / "fig9_estimates_as_payload.png",
                )
            )
    return files
